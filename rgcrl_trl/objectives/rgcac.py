"""Robust goal-conditioned actor-critic loss, RGCAC (paper, Sec. III-C, Eq. 12-26).

Equations, one line each in the methods below:

* critics (Eq. 13-17), unchanged from TD3 (``TD3Loss.value_loss``):
  ``y = r + gamma * min_z Q_target_z(s', clip(pi_target(s'||g) + clip(c * nu)), g)``,
  ``J_c(phi_z) = E[(y - Q_z(s, a, g))^2]``;
* actor (Eq. 24-25): ``J_a(theta) = E[ Q~(s, pi(s||g), g) - lambda * f ]`` with
  ``Q~ = (Q_1 + Q_2) / 2`` (Eq. 24: the *average* of the twin critics, not TD3's Q_1) and
  ``f = ||pi(s||g) - pi(s~||g)||_2`` (Eq. 4); gradients flow through both actions. The loss
  minimised is ``-J_a``;
* dual variable (Eq. 26): ``J_d(lambda) = E[ lambda * (beta - f) ]`` minimised over
  ``lambda >= 0``. Like SAC's temperature, lambda is parameterised as ``log_lambda`` (a
  parameter with its own optimiser) and the loss is ``log_lambda * (beta - mean f)`` (f
  detached): its gradient has the sign of Eq. 26's, so lambda rises while the batch's mean
  f exceeds beta and falls otherwise, at a rate set in log space, and it never goes negative.
  ``log_lambda`` is clamped to ``[log(lambda_min), log(lambda_max)]``.

Where the robustness term is taken (``robust_goals``): ``"all"`` [default, the paper: the
perturbed policy trajectories carry the hindsight goals, Eq. 10-11] averages ``f`` over the
whole HER batch; ``"desired"`` over the transitions that kept their episode's own goal
(the HER buffer's ``relabelled`` flag is False), in the ``-lambda f`` term and in the dual
step alike, and the loss-side attack runs on those rows only. Reason: on Push most
relabelled goals are already achieved where they are paired, f is small there, and a bound
on the batch mean does not carry over to the test's goals (``sota-check/goal_shift.py``;
``docs/results.md``). Experimental: on Push it lowered f but also clean success
(``docs/results.md``, "``robust_goals=desired`` costs Push success").

The perturbed observation ``s~`` is read from the batch (key ``perturbed_observation``,
written by a loss-side attack from :mod:`rgcrl_trl.attacks` on the HER-relabelled batch, so
the perturbed policy trajectories use hindsight goals, Eq. 10-11). The loss does not run the
attack itself, and the critics never see perturbed observations.

Algorithm 2's learning step, in order, is :meth:`RGCACOptimizationStepper.step`: (the batch
was sampled and HER-relabelled by the replay buffer) the loss-side attack, the critic step,
then every ``policy_update_delay`` steps (2, as in TD3) the actor step and the dual step on
that actor step's f; the target update (Eq. 18) follows as the trainer's ``post_optim`` hook.

Example:
    >>> loss = RGCACLoss(actor, critic, action_spec=env.full_action_spec["action"], beta=0.1)
    >>> loss.make_value_estimator(gamma=0.98)
    >>> out = loss(batch)  # batch holds "observation_perturbed"
    >>> sorted(k for k in out.keys() if k.startswith("loss_"))
    ['loss_actor', 'loss_lambda', 'loss_qvalue']
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import dispatch
from tensordict.utils import NestedKey
from torch import nn
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

from rgcrl_trl.attacks.objective import action_divergence
from rgcrl_trl.safety import check_finite
from rgcrl_trl.steppers import clip_gradients

from .td3 import GoalConditionedTD3Loss

#: where the robustness term and the dual step average f (module docstring)
ROBUST_GOALS = ("all", "desired")


class RGCACLoss(GoalConditionedTD3Loss):
    """TD3's twin critics + the robust actor objective and its dual variable (module doc).

    Args:
        actor_network, qvalue_network, action_spec, num_qvalue_nets, policy_noise,
            noise_clip, loss_function: as :class:`torchrl.objectives.TD3Loss`.
        action_l2: as :class:`GoalConditionedTD3Loss` (default 0; not in the paper).
        beta: upper bound of E[f] (Eq. 12; Table I: 0.1).
        lambda_init: initial dual variable (paper: not given; 1.0 like SAC's alpha).
        lambda_min, lambda_max: clamp of lambda.
        robust_goals: ``"all"`` (default) or ``"desired"``: the samples f is averaged over
            (module docstring).
    """

    @dataclass
    class _AcceptedKeys(GoalConditionedTD3Loss._AcceptedKeys):
        """Keys of TD3Loss plus:

        Attributes:
            observation (NestedKey): the clean observation read by the actor. "observation".
            perturbed_observation (NestedKey): the attacked observation s~ written by the
                loss-side attack. "observation_perturbed".
            relabelled (NestedKey): the HER buffer's per-sample hindsight flag, read with
                ``robust_goals="desired"``. "relabelled".
        """

        observation: NestedKey = "observation"
        perturbed_observation: NestedKey = "observation_perturbed"
        relabelled: NestedKey = "relabelled"

    default_keys = _AcceptedKeys
    out_keys = ["loss_actor", "loss_qvalue", "loss_lambda", "lambda", "f_mean",
                "state_action_value_actor", "pred_value", "target_value"]

    def __init__(self, actor_network, qvalue_network, *, beta: float = 0.1,
                 lambda_init: float = 1.0, lambda_min: float = 1e-4, lambda_max: float = 1e4,
                 robust_goals: str = "all", loss_function: str = "l2", **td3_kwargs):
        if not (isinstance(beta, (int, float)) and beta >= 0 and math.isfinite(beta)):
            raise ValueError(f"beta must be a finite number >= 0, got {beta!r}")
        if not (0 < lambda_min <= lambda_init <= lambda_max):
            raise ValueError(
                f"need 0 < lambda_min <= lambda_init <= lambda_max, got "
                f"{lambda_min!r}, {lambda_init!r}, {lambda_max!r}")
        if robust_goals not in ROBUST_GOALS:
            raise ValueError(f"robust_goals must be one of {ROBUST_GOALS}, got {robust_goals!r}")
        super().__init__(actor_network, qvalue_network, loss_function=loss_function,
                         **td3_kwargs)
        self.robust_goals = robust_goals
        if self.tensor_keys.observation != self.obs_key:
            raise ValueError(f"RGCACLoss: the observation key {self.tensor_keys.observation!r} "
                             f"is not the actor's first in_key {self.obs_key!r}")
        self.beta = float(beta)
        self.log_lambda = nn.Parameter(torch.tensor(math.log(lambda_init)))
        self.register_buffer("min_log_lambda", torch.tensor(math.log(lambda_min)))
        self.register_buffer("max_log_lambda", torch.tensor(math.log(lambda_max)))

    @property
    def lambda_(self) -> torch.Tensor:
        """The dual variable lambda >= 0 (detached), after clamping ``log_lambda``."""
        with torch.no_grad():
            self.log_lambda.clamp_(self.min_log_lambda, self.max_log_lambda)
            return self.log_lambda.exp()

    def _set_in_keys(self):
        super()._set_in_keys()
        self._in_keys = list(set(self._in_keys) | {self.tensor_keys.perturbed_observation})

    def _perturbed(self, tensordict: TensorDictBase) -> torch.Tensor:
        key = self.tensor_keys.perturbed_observation
        perturbed = tensordict.get(key, None)
        if perturbed is None:
            raise KeyError(
                f"RGCACLoss: the batch has no perturbed observation under {key!r}; run a "
                f"loss-side attack on the batch first (or set_keys(perturbed_observation=...))")
        return perturbed

    def _divergence(self, obs, obs_perturbed, goal) -> tuple[torch.Tensor, torch.Tensor]:
        # the clean and the perturbed observation go through the actor as one batch of 2B
        both = self.policy(torch.cat([obs, obs_perturbed]), torch.cat([goal, goal]))
        action, action_perturbed = both.chunk(2)
        return action, action_divergence(action, action_perturbed)                # Eq. 4

    def robust_mask(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """``[B]`` bool of the samples f is averaged over, or ``None`` for all of them."""
        if self.robust_goals == "all":
            return None
        key = self.tensor_keys.relabelled
        relabelled = tensordict.get(key, None)
        if relabelled is None:
            raise KeyError(f"RGCACLoss(robust_goals='desired'): the batch has no {key!r} flag; "
                           f"sample it from rgcrl_trl.her's HER buffer (HERTransform writes it)")
        return ~relabelled.reshape(tensordict.shape)

    def _inputs(self, tensordict: TensorDictBase):
        """Normalised ``(s, s~, g)`` of the batch (``ValueError`` naming an entry that holds
        inf or nan)."""
        raw = {self.obs_key: tensordict.get(self.obs_key),
               self.tensor_keys.perturbed_observation: self._perturbed(tensordict),
               self.goal_key: tensordict.get(self.goal_key)}
        check_finite(raw, type(self).__name__)
        obs, goal = self.normalize(raw[self.obs_key], raw[self.goal_key])
        obs_perturbed, _ = self.normalize(raw[self.tensor_keys.perturbed_observation],
                                          raw[self.goal_key])
        return obs, obs_perturbed, goal

    def policy_divergence(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(pi(s||g), f)`` with ``f = ||pi(s||g) - pi(s~||g)||_2`` per sample (Eq. 4)."""
        return self._divergence(*self._inputs(tensordict))

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """``-J_a`` (Eq. 25): ``-Q~(s, pi(s||g), g) + lambda * f`` reduced over the batch,
        with ``Q~`` the mean of the twin critics (Eq. 24), detached; plus the optional
        :meth:`action_penalty` (``action_l2``, not in the paper; 0 by default)."""
        obs, obs_perturbed, goal = self._inputs(tensordict)
        action, f = self._divergence(obs, obs_perturbed, goal)                  # Eq. 4
        q = self.q_values(obs, goal, action, detach=True)                       # [Z, B]
        q_avg = q.mean(0)                                                       # Eq. 24
        mask = self.robust_mask(tensordict)
        if mask is None:
            f_robust, f_seen = f, f
        else:   # the mean of f * weight over the batch is the mean of f over the mask
            weight = mask.to(f.dtype) / mask.to(f.dtype).mean().clamp_min(1.0 / f.numel())
            f_robust, f_seen = f * weight, f[mask]
        loss_actor = self._reduce(-q_avg + self.lambda_ * f_robust               # -J_a, Eq. 25
                                  + self.action_penalty(action), tensordict)    # (option)
        return loss_actor, {"f": f_seen.detach(), "state_action_value_actor": q.detach()}

    def lambda_loss_from_f(self, f: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Eq. 26 as ``log_lambda * (beta - mean f)`` with ``f`` detached (no sample of f: no
        dual step)."""
        if f.numel() == 0:
            f = torch.full((1,), self.beta, device=self.log_lambda.device)
        f_mean = f.detach().mean()
        loss_lambda = self.log_lambda * (self.beta - f_mean)    # Eq. 26 (log-parameterised)
        return loss_lambda, {"f_mean": f_mean}

    def lambda_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        """Eq. 26 on the batch's f (computed without gradient)."""
        with torch.no_grad():
            _, f = self.policy_divergence(tensordict)
        mask = self.robust_mask(tensordict)
        return self.lambda_loss_from_f(f if mask is None else f[mask])

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        loss_qvalue, value_meta = self.value_loss(tensordict)
        loss_actor, actor_meta = self.actor_loss(tensordict)
        loss_lambda, lambda_meta = self.lambda_loss_from_f(actor_meta["f"])
        tensordict.set(self.tensor_keys.priority, value_meta["td_error"].detach().max(0)[0])
        return TensorDict({
            "loss_qvalue": loss_qvalue,
            "loss_actor": loss_actor,
            "loss_lambda": loss_lambda,
            "lambda": self.lambda_,
            "f_mean": lambda_meta["f_mean"],
            "state_action_value_actor": actor_meta["state_action_value_actor"].mean(),
            "pred_value": value_meta["pred_value"].mean(),
            "target_value": value_meta["target_value"].mean(),
        }, [])


class RGCACOptimizationStepper(TD3OptimizationStepper):
    """One learning step of Algorithm 2 (lines 9-17), in the order the paper gives it.

    ``step(trainer, batch)`` on a sampled, HER-relabelled batch:

    1. the loss-side attack writes ``s~`` (Eq. 3, 11) on the batches whose actor is updated
       (the critic never reads ``s~``); with ``attack=None`` the batch must carry it;
    2. critic step on ``loss.value_loss`` (Eq. 14-17);
    3. every ``policy_update_delay`` steps: actor step on ``loss.actor_loss`` (Eq. 24-25),
       then the dual step (Eq. 26) on that actor step's f.

    The target update (Eq. 18) is the trainer's ``post_optim`` hook (``PolyakUpdate``:
    TorchRL's ``SoftUpdate`` with a one-pass step).
    Gradient clipping (the trainer's ``clip_norm``) and priority updates are TorchRL's
    ``TD3OptimizationStepper``'s. Its ``state_dict`` adds the dual optimiser's state.
    """

    def __init__(self, optimizer_actor, optimizer_critic, optimizer_lambda, *, attack=None,
                 policy_update_delay: int = 2, zero_grad_set_to_none: bool = True):
        super().__init__(optimizer_actor, optimizer_critic,
                         policy_update_delay=policy_update_delay,
                         zero_grad_set_to_none=zero_grad_set_to_none)
        self.optimizer_lambda = optimizer_lambda
        self.attack = attack
        self._last_actor_metrics: dict = {}  # reported on critic-only steps (stable keys)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "optimizer_lambda": self.optimizer_lambda.state_dict()}

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        self.optimizer_lambda.load_state_dict(state_dict["optimizer_lambda"])

    def _attack(self, loss: RGCACLoss, batch: TensorDictBase) -> TensorDictBase:
        """The loss-side attack on the rows whose f the loss reads (all of them, or with
        ``robust_goals="desired"`` those of un-relabelled goals; the others keep s~ = s)."""
        mask = loss.robust_mask(batch)
        if mask is None:
            return self.attack(batch)
        key = loss.tensor_keys.perturbed_observation
        perturbed = batch.get(loss.tensor_keys.observation).clone()
        if bool(mask.any()):
            perturbed[mask] = self.attack(batch[mask]).get(key)
        batch.set(key, perturbed)
        return batch

    def _descend(self, trainer, loss: torch.Tensor, optimizer, clip: bool = True) -> None:
        loss.backward()
        if clip and trainer.clip_norm is not None:
            clip_gradients(optimizer, trainer.clip_grad_norm, trainer.clip_norm)
        optimizer.step()
        optimizer.zero_grad(set_to_none=self.zero_grad_set_to_none)

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        loss = trainer.loss_module
        self._update_counter += 1
        update_actor = self._update_counter % self.policy_update_delay == 0
        if update_actor and self.attack is not None:
            sub_batch = self._attack(loss, sub_batch)                   # Eq. 3, 11: s~
        q_loss, q_meta = trainer.compute_loss(sub_batch, method="value_loss")   # Eq. 14
        self._descend(trainer, q_loss, self.optimizer_critic)
        if update_actor:
            actor_loss, actor_meta = trainer.compute_loss(sub_batch, method="actor_loss")
            self._descend(trainer, actor_loss, self.optimizer_actor)     # Eq. 25
            lambda_loss, lambda_meta = loss.lambda_loss_from_f(actor_meta["f"])
            self._descend(trainer, lambda_loss, self.optimizer_lambda, clip=False)  # Eq. 26
            self._last_actor_metrics = {
                "loss_actor": actor_loss.detach(), "loss_lambda": lambda_loss.detach(),
                "f_mean": lambda_meta["f_mean"],
                "q_actor": actor_meta["state_action_value_actor"].mean()}
        replay_buffer = getattr(trainer, "replay_buffer", None)
        if replay_buffer is not None and hasattr(replay_buffer, "update_tensordict_priority"):
            sub_batch.set(loss.tensor_keys.priority, q_meta["td_error"].detach().max(0)[0])
            replay_buffer.update_tensordict_priority(sub_batch)
        out = {"loss_qvalue": q_loss.detach(), "pred_value": q_meta["pred_value"].mean()}
        zero = torch.zeros(())  # before the first actor step only
        for key in ("loss_actor", "loss_lambda", "f_mean", "q_actor"):
            out[key] = self._last_actor_metrics.get(key, zero)
        out["lambda"] = loss.lambda_
        return TensorDict(out, [])
