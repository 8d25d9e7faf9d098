"""Fused TD3 learning steps: TorchRL's equations computed directly on the weight tensors.

:class:`FusedTD3OptimizationStepper` takes the place of TorchRL's
:class:`~torchrl.trainers.algorithms.td3.TD3OptimizationStepper` (same arguments, same
``state_dict``, same outputs). It computes the ``TD3Loss`` that the trainer holds,
``trainer.loss_module``, from that loss's own parameter tensors, and steps the same
optimisers, so checkpoints, ``SoftUpdate`` and the collector's policy are untouched:

* critics (Eq. 13-17): ``y = r + gamma * (1 - terminated) * min_z Q'_z(s', clip(pi'(s'||g)
  + clip(c * nu, -noise_clip, noise_clip)))``, ``J_c = mean_b sum_z dist(Q_z(s, a, g), y)``;
* actor, every ``policy_update_delay`` critic steps, with the critics just updated:
  ``J_a = -mean_b Q_1(s, pi(s||g), g)``.

The smoothing noise is drawn with ``torch.randn_like(action)`` before any other draw, as
``TD3Loss.value_loss`` does, so under one seed both paths use the same noise and their losses
and parameters agree up to float rounding (``tests/test_fused.py``).

Why it is faster (one update, PickAndPlace, batch 256, 1 thread: 10.3 -> 7.1 ms CPU, 6.5 ms
with ``Adam(fused=True)``; ``docs/BENCHMARKS.md``): the twin critics are one batched matrix
product per layer (``baddbmm`` on the loss's stacked ``[2, out, in]`` weights) instead of a
``vmap`` over a TensorDict module; the inputs are normalised once per step and shared by
every network; the TD3 actor loss evaluates only the first critic, which is the only one its
gradient depends on (TorchRL evaluates both); and no TensorDict is built inside the step.

What it does not do: it only knows the project's networks
(:class:`~rgcrl_trl.models.GoalConditionedActorNet` /
:class:`~rgcrl_trl.models.GoalConditionedCriticNet` with ``Linear``/``ReLU`` MLPs, one shared
normaliser), TorchRL's TD(0) value estimator, ``reduction="mean"``, and batches without
priority weights or loss masks. Anything else takes TorchRL's own path (``fused="auto"``,
the default) or raises (``fused=True``). It does not update target networks (the
``SoftUpdate`` hook still does) and does not log the actor's Q-values (the TorchRL stepper
does not either).

Example:
    >>> stepper = FusedTD3OptimizationStepper(optim_actor, optim_critic, policy_update_delay=2)
    >>> trainer = make_trainer(cfg, collector, loss, stepper, logger)   # as with TorchRL's
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl.objectives.utils import distance_loss
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

__all__ = ["FusedTD3", "FusedTD3OptimizationStepper", "Unsupported"]

FUSED_CHOICES = ("auto", True, False)


class Unsupported(TypeError):
    """The loss or its networks are outside what the fused path implements."""


def _nxt(key):
    return ("next", *((key,) if isinstance(key, str) else key))


def _mlp_layers(params: TensorDictBase, mlp: nn.Module, prefix: tuple) -> list[list]:
    """``[[W, b, relu_after], ...]`` of a ``Linear``/``ReLU`` Sequential, read from ``params``."""
    layers: list[list] = []
    for name, m in mlp.named_children():
        if isinstance(m, nn.Linear) and m.bias is not None:
            layers.append([params.get((*prefix, name, "weight")),
                           params.get((*prefix, name, "bias")), False])
        elif isinstance(m, nn.ReLU) and layers and not layers[-1][2]:
            layers[-1][2] = True
        else:
            raise Unsupported(f"fused path: MLP layer {name}={m!r} is not Linear(bias)/ReLU")
    if not layers:
        raise Unsupported("fused path: empty MLP")
    return layers


def mlp_forward(x: torch.Tensor, layers) -> torch.Tensor:
    """``Linear``/``ReLU`` chain; stacked ``[Z, out, in]`` weights take ``x`` as ``[Z, B, in]``."""
    for w, b, relu in layers:
        if w.dim() == 2:
            x = torch.addmm(b, x, w.t())           # what F.linear runs for a 2-D input
        else:
            x = torch.baddbmm(b.unsqueeze(-2), x, w.transpose(-1, -2))
        if relu:
            x = torch.relu(x)
    return x


def _detached(layers, index=None):
    return [[w.detach() if index is None else w.detach()[index],
             b.detach() if index is None else b.detach()[index], r] for w, b, r in layers]


class FusedTD3:
    """The tensors and equations of a ``TD3Loss`` (or subclass) over the project's networks.

    Built from a loss with :meth:`from_loss` (raises :class:`Unsupported` otherwise). It holds
    references to the loss's parameter tensors (the ones its optimisers update in place), not
    copies.
    """

    def __init__(self, loss):
        from torchrl.objectives.value import TD0Estimator

        from rgcrl_trl.models import GoalConditionedActorNet, GoalConditionedCriticNet

        actor_net = getattr(loss.actor_network, "module", None)
        critic_net = getattr(loss.qvalue_network, "module", None)
        if not isinstance(actor_net, GoalConditionedActorNet) or \
                not isinstance(critic_net, GoalConditionedCriticNet):
            raise Unsupported("fused path: networks are not the project's goal-conditioned nets")
        if actor_net.normalizer is not critic_net.normalizer:
            raise Unsupported("fused path: actor and critic must share one normaliser")
        if not isinstance(loss.value_estimator, TD0Estimator):
            raise Unsupported("fused path: only TorchRL's TD(0) value estimator")
        if loss.reduction != "mean":
            raise Unsupported("fused path: only reduction='mean'")
        self.loss = loss
        self.normalizer = actor_net.normalizer
        keys = loss.tensor_keys
        self.obs_key, self.goal_key = loss.actor_network.in_keys
        if list(loss.qvalue_network.in_keys) != [self.obs_key, self.goal_key, keys.action]:
            raise Unsupported("fused path: critic in_keys must be (obs, goal, action)")
        self.action_key = keys.action
        self.reward_key, self.terminated_key = _nxt(keys.reward), _nxt(keys.terminated)
        self.next_obs_key, self.next_goal_key = _nxt(self.obs_key), _nxt(self.goal_key)
        self.special_keys = [keys.priority_weight, *loss._loss_mask_keys()]
        mlp = ("module", "mlp")
        self.actor = _mlp_layers(loss.actor_network_params, actor_net.mlp, mlp)
        self.actor_target = _mlp_layers(loss.target_actor_network_params, actor_net.mlp, mlp)
        self.critic = _mlp_layers(loss.qvalue_network_params, critic_net.mlp, mlp)
        self.critic_target = _mlp_layers(loss.target_qvalue_network_params, critic_net.mlp, mlp)
        p, tp = loss.actor_network_params, loss.target_actor_network_params
        self.scale, self.bias = p.get(("module", "scale")), p.get(("module", "bias"))
        self.t_scale, self.t_bias = tp.get(("module", "scale")), tp.get(("module", "bias"))
        self.inv_scale = loss.qvalue_network_params.get(("module", "inv_scale")).unsqueeze(-2)
        self.t_inv_scale = loss.target_qvalue_network_params.get(
            ("module", "inv_scale")).unsqueeze(-2)
        self.n_critics = loss.num_qvalue_nets

    @classmethod
    def try_from_loss(cls, loss, fused) -> "FusedTD3 | None":
        if fused not in FUSED_CHOICES:
            raise ValueError(f"fused must be one of {FUSED_CHOICES}, got {fused!r}")
        if fused is False:
            return None
        try:
            return cls(loss)
        except Unsupported:
            if fused is True:
                raise
            return None

    def check_optimizer(self, optimizer, layers, name: str) -> None:
        """Every tensor the optimiser steps must be one this path differentiates."""
        ours = {id(t) for w, b, _ in layers for t in (w, b)}
        for group in optimizer.param_groups:
            for p in group["params"]:
                if id(p) not in ours:
                    raise Unsupported(f"fused path: the {name} optimiser steps a tensor that "
                                      f"is not one of the loss's {name} weights")

    def supports(self, batch: TensorDictBase) -> bool:
        keys = batch.keys(True)
        return not any(k in keys for k in self.special_keys)

    # ------------------------------------------------------------------ networks
    def normalize(self, obs, goal):
        if self.normalizer is None:
            return obs, goal
        return self.normalizer.obs(obs), self.normalizer.goal(goal)

    def normalize_obs(self, obs):
        return obs if self.normalizer is None else self.normalizer.obs(obs)

    def pi(self, layers, scale, bias, obs_n, goal_n):
        """``pi(s||g)`` on normalised inputs (GoalConditionedActorNet.forward)."""
        return torch.tanh(mlp_forward(torch.cat([obs_n, goal_n], -1), layers)) * scale + bias

    def q(self, layers, inv_scale, obs_n, goal_n, action):
        """``[Z, B]`` values of the stacked critics (GoalConditionedCriticNet.forward); with
        a single critic's ``[out, in]`` weights, ``[B]``."""
        og = torch.cat([obs_n, goal_n], -1)
        if layers[0][0].dim() == 3:
            z = layers[0][0].shape[0]
            x = torch.cat([og.expand(z, *og.shape), action * inv_scale], -1)
        else:
            x = torch.cat([og, action * inv_scale], -1)
        return mlp_forward(x, layers).squeeze(-1)

    # ------------------------------------------------------------------ losses
    def inputs(self, batch):
        return self.normalize(batch.get(self.obs_key), batch.get(self.goal_key))

    def value_loss(self, batch, obs_n, goal_n):
        """``(loss, current Q [Z, B], target y [B])`` exactly as ``TD3Loss.value_loss``."""
        loss = self.loss
        action = batch.get(self.action_key)
        noise = (torch.randn_like(action) * loss.policy_noise).clamp(-loss.noise_clip,
                                                                      loss.noise_clip)
        with torch.no_grad():
            nobs_n, ngoal_n = self.normalize(batch.get(self.next_obs_key),
                                             batch.get(self.next_goal_key))
            next_action = (self.pi(self.actor_target, self.t_scale, self.t_bias, nobs_n, ngoal_n)
                           + noise).clamp(loss.min_action, loss.max_action)
            next_q = self.q(self.critic_target, self.t_inv_scale, nobs_n, ngoal_n,
                            next_action).min(0)[0]                        # Eq. 16
            not_terminated = (~batch.get(self.terminated_key)).int()
            target = (batch.get(self.reward_key) + loss.value_estimator.gamma * not_terminated
                      * next_q.unsqueeze(-1)).squeeze(-1)                 # Eq. 15 (TD(0))
        current = self.q(self.critic, self.inv_scale, obs_n, goal_n, action)   # [Z, B]
        loss_q = distance_loss(current, target.expand_as(current),
                               loss_function=loss.loss_function).sum(0).mean()  # Eq. 14
        return loss_q, current, target

    def td3_actor_loss(self, obs_n, goal_n):
        """``-mean Q_1(s, pi(s||g), g)`` with the critics detached (TD3Loss.actor_loss)."""
        action = self.pi(self.actor, self.scale, self.bias, obs_n, goal_n)
        q1 = self.q(_detached(self.critic, 0), self.inv_scale[0], obs_n, goal_n, action)
        return (-q1).mean()


def _clip(trainer, params):
    clip_norm = getattr(trainer, "clip_norm", None)
    if clip_norm is None:
        return
    if getattr(trainer, "clip_grad_norm", True):
        torch.nn.utils.clip_grad_norm_(params, clip_norm)
    else:
        torch.nn.utils.clip_grad_value_(params, clip_norm)


def _update_priority(trainer, loss, batch, current, target):
    replay_buffer = getattr(trainer, "replay_buffer", None)
    if replay_buffer is not None and hasattr(replay_buffer, "update_tensordict_priority"):
        td_error = (current.detach() - target).pow(2).max(0)[0]
        batch.set(getattr(loss.tensor_keys, "priority", "td_error"), td_error)
        replay_buffer.update_tensordict_priority(batch)


class FusedTD3OptimizationStepper(TD3OptimizationStepper):
    """Drop-in :class:`~torchrl.trainers.algorithms.td3.TD3OptimizationStepper` computing the
    trainer's ``TD3Loss`` on its weight tensors (module docstring).

    Args:
        optimizer_actor, optimizer_critic, policy_update_delay, zero_grad_set_to_none,
            actor_loss_key, critic_loss_key: as TorchRL's stepper.
        fused: ``"auto"`` (default: fused when the loss is supported, TorchRL's path
            otherwise), ``True`` (raise :class:`Unsupported` if not) or ``False``.
    """

    def __init__(self, optimizer_actor, optimizer_critic, *, policy_update_delay: int = 2,
                 zero_grad_set_to_none: bool = True, actor_loss_key: str = "loss_actor",
                 critic_loss_key: str = "loss_qvalue", fused="auto"):
        super().__init__(optimizer_actor, optimizer_critic,
                         policy_update_delay=policy_update_delay,
                         zero_grad_set_to_none=zero_grad_set_to_none,
                         actor_loss_key=actor_loss_key, critic_loss_key=critic_loss_key)
        if fused not in FUSED_CHOICES:
            raise ValueError(f"fused must be one of {FUSED_CHOICES}, got {fused!r}")
        self.fused = fused
        self._core: FusedTD3 | None = None
        self._core_loss = None

    def core(self, loss) -> FusedTD3 | None:
        """The :class:`FusedTD3` of ``loss`` (built once), or ``None`` for TorchRL's path."""
        if self._core_loss is not loss:
            core = FusedTD3.try_from_loss(loss, self.fused)
            if core is not None:
                try:
                    core.check_optimizer(self.optimizer_critic, core.critic, "critic")
                    core.check_optimizer(self.optimizer_actor, core.actor, "actor")
                except Unsupported:
                    if self.fused is True:
                        raise
                    core = None
            self._core, self._core_loss = core, loss
        return self._core

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        loss = trainer.loss_module
        core = self.core(loss)
        if core is None or not core.supports(sub_batch):
            return super().step(trainer, sub_batch)
        self._update_counter += 1
        none = self.zero_grad_set_to_none
        obs_n, goal_n = core.inputs(sub_batch)
        q_loss, current, target = core.value_loss(sub_batch, obs_n, goal_n)      # Eq. 14
        # the loss module's forward (and so NonFiniteGuard's loss hook) is not called on this
        # path: the guard reads these to name a non-finite loss term in its gradient error
        self.last_losses = {self.critic_loss_key: q_loss.detach()}
        q_loss.backward()
        _clip(trainer, list(self._params(self.optimizer_critic)))
        self.optimizer_critic.step()
        self.optimizer_critic.zero_grad(set_to_none=none)
        actor_loss = q_loss.new_zeros(())
        if self._update_counter % self.policy_update_delay == 0:
            actor_loss = core.td3_actor_loss(obs_n, goal_n)
            self.last_losses[self.actor_loss_key] = actor_loss.detach()
            actor_loss.backward()
            _clip(trainer, list(self._params(self.optimizer_actor)))
            self.optimizer_actor.step()
            self.optimizer_actor.zero_grad(set_to_none=none)
        _update_priority(trainer, loss, sub_batch, current, target)
        return TensorDict({self.critic_loss_key: q_loss.detach(),
                           self.actor_loss_key: actor_loss.detach()}, batch_size=[])
