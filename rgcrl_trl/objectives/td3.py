"""TD3 for goal-conditioned agents: TorchRL's ``TD3Loss`` computed on stacked twin critics.

:class:`GoalConditionedTD3Loss` is a :class:`torchrl.objectives.TD3Loss` (same arguments,
keys, parameters, ``state_dict``, outputs and target networks, so ``SoftUpdate``, TorchRL's
``TD3OptimizationStepper`` and old checkpoints work unchanged) whose sub-losses evaluate the
project's networks (:mod:`rgcrl_trl.models`) directly on the loss's parameter tensors:

* critics (Eq. 13-17): ``y = r + gamma * (1 - terminated) * min_z Q'_z(s', a', g)`` with
  ``a' = clip(pi'(s'||g) + clip(c * nu, -noise_clip, noise_clip))`` and the critic loss
  ``sum_z dist(Q_z(s, a, g), y)``, reduced over the batch (:meth:`value_loss`); ``y`` is
  clamped to the return's range when the value estimator is a
  :class:`~rgcrl_trl.objectives.bounded_target.BoundedTD0Estimator` (off by default);
* actor: ``-Q_1(s, pi(s||g), g)`` with the critics detached (:meth:`actor_loss`), plus, with
  ``action_l2 > 0`` (off by default), the original HER code's ``action_l2 * mean((pi /
  a_max)^2)`` (:mod:`rgcrl_trl.objectives.action_penalty`).

The twin critics are one batched matrix product per layer on the loss's stacked ``[Z, out,
in]`` weights (:func:`rgcrl_trl.models.mlp_apply`), the inputs are normalised once per
sub-loss, and no TensorDict is built inside it. Any other network (not a
:class:`~rgcrl_trl.models.GoalConditionedActorNet` / ``GoalConditionedCriticNet`` pair on one
shared normaliser) is evaluated through its TensorDict module instead, so the equations
below hold for any actor and critic; a value estimator other than TD(0) takes TorchRL's own
``value_loss``. The smoothing noise is drawn with ``torch.randn_like(action)`` before any
other draw, as ``TD3Loss.value_loss`` does, so both give the same numbers under one seed
(``tests/test_losses.py``).

Example:
    >>> loss = GoalConditionedTD3Loss(actor, critic, action_spec=env.full_action_spec["action"],
    ...                               num_qvalue_nets=2, loss_function="l2")
    >>> loss.make_value_estimator(gamma=0.98)
    >>> stepper = TD3OptimizationStepper(optim_actor, optim_critic, policy_update_delay=2)
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.objectives import TD3Loss
from torchrl.objectives.utils import distance_loss
from torchrl.objectives.value import TD0Estimator

from rgcrl_trl.models import (GoalConditionedActorNet, GoalConditionedCriticNet, actor_head,
                              critic_input, mlp_apply, mlp_weights)
from rgcrl_trl.safety import check_finite

from .action_penalty import action_l2_penalty, check_action_l2
from .bounded_target import BoundedTD0Estimator

__all__ = ["GoalConditionedTD3Loss"]


def next_key(key):
    """``("next", *key)``: the key of the same entry at the next step."""
    return ("next", *((key,) if isinstance(key, str) else key))


class GoalConditionedTD3Loss(TD3Loss):
    """:class:`torchrl.objectives.TD3Loss` on stacked twin critics (module docstring).

    Args: as :class:`torchrl.objectives.TD3Loss`, plus ``action_l2`` (default 0: none), the
    weight of the actor's action penalty (:mod:`rgcrl_trl.objectives.action_penalty`). The
    actor reads ``(observation, goal)`` keys and the critic ``(observation, goal, action)``.
    """

    def __init__(self, actor_network, qvalue_network, *, action_l2: float = 0.0, **td3_kwargs):
        action_l2 = check_action_l2(action_l2)
        super().__init__(actor_network, qvalue_network, **td3_kwargs)
        self.action_l2 = action_l2
        self.obs_key, self.goal_key = list(actor_network.in_keys)
        self._stacked = None  # the stacked weights, read once (see stacked_networks)

    # ------------------------------------------------------------------ networks
    def stacked_networks(self) -> dict | None:
        """``{name: (layers, head)}`` of the actor, target actor, critic and target critic as
        tensors of this loss's parameters (the ones the optimisers and ``SoftUpdate`` update
        in place), or ``None`` when the networks are not the project's."""
        if self._stacked is None:
            actor = getattr(self.actor_network, "module", None)
            critic = getattr(self.qvalue_network, "module", None)
            if not (isinstance(actor, GoalConditionedActorNet)
                    and isinstance(critic, GoalConditionedCriticNet)
                    and actor.normalizer is critic.normalizer
                    and list(self.qvalue_network.in_keys) == [self.obs_key, self.goal_key,
                                                              self.tensor_keys.action]):
                self._stacked = False
                return None
            nets = {"normalizer": actor.normalizer}
            for name, params, mlp in (
                    ("actor", self.actor_network_params, actor.mlp),
                    ("target_actor", self.target_actor_network_params, actor.mlp),
                    ("critic", self.qvalue_network_params, critic.mlp),
                    ("target_critic", self.target_qvalue_network_params, critic.mlp)):
                layers = mlp_weights(params, mlp, ("module", "mlp"))
                if layers is None:
                    self._stacked = False
                    return None
                head = ((params.get(("module", "scale")), params.get(("module", "bias")))
                        if "actor" in name else params.get(("module", "inv_scale")).unsqueeze(-2))
                nets[name] = (layers, head)
            self._stacked = nets
        return self._stacked or None

    def _apply(self, fn):   # LossModule._apply's signature
        self._stacked = None  # .to(device) / .double() replace the tensors: read them again
        return super()._apply(fn)

    def normalize(self, obs: torch.Tensor, goal: torch.Tensor):
        """The networks' normalised inputs (the raw ones for networks that normalise inside)."""
        nets = self.stacked_networks()
        if nets is None or nets["normalizer"] is None:
            return obs, goal
        return nets["normalizer"](obs, goal)

    def policy(self, obs, goal, *, target: bool = False) -> torch.Tensor:
        """``pi(s||g)`` (or the target actor's) on :meth:`normalize`'d inputs."""
        nets = self.stacked_networks()
        if nets is None:
            params = self.target_actor_network_params if target else self.actor_network_params
            with params.to_module(self.actor_network):
                td = self.actor_network(TensorDict({self.obs_key: obs, self.goal_key: goal},
                                                   obs.shape[:-1]))
            return td.get(self.tensor_keys.action)
        layers, (scale, bias) = nets["target_actor" if target else "actor"]
        return actor_head(mlp_apply(torch.cat([obs, goal], -1), layers), scale, bias)

    def q_values(self, obs, goal, action, *, target: bool = False, detach: bool = False,
                 index: int | None = None) -> torch.Tensor:
        """``[Z, B]`` values of the Z critics (or target critics) on :meth:`normalize`'d
        inputs, or ``[B]`` of critic ``index`` only; with ``detach``, no gradient reaches the
        critics' parameters."""
        nets = self.stacked_networks()
        if nets is None:
            params = self.target_qvalue_network_params if target else self.qvalue_network_params
            params = params.detach() if detach else params
            inputs = TensorDict({self.obs_key: obs, self.goal_key: goal,
                                 self.tensor_keys.action: action}, obs.shape[:-1])
            values = []
            for z in range(self.num_qvalue_nets) if index is None else (index,):
                with params[z].to_module(self.qvalue_network):
                    td = self.qvalue_network(inputs.clone(False))
                values.append(td.get(self.tensor_keys.state_action_value).squeeze(-1))
            return torch.stack(values) if index is None else values[0]
        layers, inv_scale = nets["target_critic" if target else "critic"]
        if index is not None:
            layers = [(w[index], b[index], relu) for w, b, relu in layers]
            inv_scale = inv_scale[index]
        if detach:
            layers = [(w.detach(), b.detach(), relu) for w, b, relu in layers]
        batch = obs.shape[:-1]
        obs, goal, action = (x.reshape(-1, x.shape[-1]) for x in (obs, goal, action))
        if layers[0][0].dim() == 3:                      # all critics: a leading [Z] dim
            z = layers[0][0].shape[0]
            obs, goal = obs.expand(z, *obs.shape), goal.expand(z, *goal.shape)
            action = action.expand(z, *action.shape)
        values = mlp_apply(critic_input(obs, goal, action, inv_scale), layers).squeeze(-1)
        return values.reshape(*values.shape[:-1], *batch)

    def _reduce(self, per_sample: torch.Tensor, tensordict: TensorDictBase) -> torch.Tensor:
        # TorchRL's reduction: priority weights and loss masks of the batch, `reduction`
        # (protected methods of LossModule, the API its subclasses use)
        return self._reduce_loss(per_sample, tensordict=tensordict,
                                 weights=self._maybe_get_priority_weight(tensordict))

    def action_penalty(self, action: torch.Tensor) -> torch.Tensor | float:
        """``action_l2 * mean((a / a_max)^2)`` per sample, or ``0.0`` when ``action_l2`` is 0
        (nothing computed: the loss is exactly TD3's)."""
        if self.action_l2 == 0:
            return 0.0
        return self.action_l2 * action_l2_penalty(action, self.max_action)

    # ------------------------------------------------------------------ losses
    def value_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Eq. 14-17: the clipped double-Q critic loss (TD(0) target with policy smoothing).

        Raises ``ValueError`` naming the entry if an input holds inf or nan."""
        keys = self.tensor_keys
        check_finite({k: tensordict.get(k) for k in (
            self.obs_key, self.goal_key, keys.action, next_key(self.obs_key),
            next_key(self.goal_key), next_key(keys.reward))}, f"{type(self).__name__}.value_loss")
        if not isinstance(self.value_estimator, TD0Estimator):
            return super().value_loss(tensordict)
        action = tensordict.get(keys.action)
        noise = (torch.randn_like(action) * self.policy_noise).clamp(
            -self.noise_clip, self.noise_clip)                                   # Eq. 16's nu
        with torch.no_grad():
            next_obs, next_goal = self.normalize(tensordict.get(next_key(self.obs_key)),
                                                 tensordict.get(next_key(self.goal_key)))
            next_action = (self.policy(next_obs, next_goal, target=True) + noise).clamp(
                self.min_action, self.max_action)                                # Eq. 16
            next_q = self.q_values(next_obs, next_goal, next_action,
                                   target=True).min(0).values                   # Eq. 15
            not_terminated = (~tensordict.get(next_key(keys.terminated))).squeeze(-1).float()
            target = (tensordict.get(next_key(keys.reward)).squeeze(-1)
                      + self.value_estimator.gamma * not_terminated * next_q)   # Eq. 15
            if isinstance(self.value_estimator, BoundedTD0Estimator):           # clip_target
                target = self.value_estimator.bound(target)
        obs, goal = self.normalize(tensordict.get(self.obs_key), tensordict.get(self.goal_key))
        current = self.q_values(obs, goal, action)                               # [Z, B]
        loss = distance_loss(current, target.expand_as(current),
                             loss_function=self.loss_function).sum(0)           # Eq. 14
        return self._reduce(loss, tensordict), {
            "td_error": (current.detach() - target).pow(2), "next_state_value": next_q,
            "pred_value": current.detach(), "target_value": target}

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """TD3's deterministic policy gradient: ``-Q_1(s, pi(s||g), g)``, critics detached,
        plus :meth:`action_penalty`.

        Only the first critic is evaluated (the only one the gradient depends on; TorchRL's
        evaluates all of them), so ``state_action_value_actor`` is ``[1, B]``."""
        raw = {self.obs_key: tensordict.get(self.obs_key),
               self.goal_key: tensordict.get(self.goal_key)}
        check_finite(raw, f"{type(self).__name__}.actor_loss")
        obs, goal = self.normalize(raw[self.obs_key], raw[self.goal_key])
        action = self.policy(obs, goal)
        q1 = self.q_values(obs, goal, action, detach=True, index=0)
        return self._reduce(-q1 + self.action_penalty(action), tensordict), {"state_action_value_actor": q1.detach()[None]}
