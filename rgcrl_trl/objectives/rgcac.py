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

The perturbed observation ``s~`` is read from the batch (key ``perturbed_observation``,
written by a loss-side attack from :mod:`rgcrl_trl.attacks` on the HER-relabelled batch, so
the perturbed policy trajectories use hindsight goals, Eq. 10-11). The loss does not run the
attack itself, and the critics never see perturbed observations.

The policy-update delay is the stepper's choice (:class:`RGCACOptimizationStepper`,
default 2 as in TD3): the actor and lambda are updated together, every ``delay`` critic steps.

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
from torchrl.objectives import TD3Loss
from torchrl.trainers import TrainerHookBase

from .fused import FusedTD3, FusedTD3OptimizationStepper, Unsupported, _detached


class RGCACLoss(TD3Loss):
    """TD3's twin critics + the robust actor objective and its dual variable (module doc).

    Args:
        actor_network, qvalue_network, action_spec, num_qvalue_nets, policy_noise,
            noise_clip, loss_function: as :class:`torchrl.objectives.TD3Loss`.
        beta: upper bound of E[f] (Eq. 12; Table I: 0.1).
        lambda_init: initial dual variable (paper: not given; 1.0 like SAC's alpha).
        lambda_min, lambda_max: clamp of lambda.
    """

    @dataclass
    class _AcceptedKeys(TD3Loss._AcceptedKeys):
        """Keys of TD3Loss plus:

        Attributes:
            observation (NestedKey): the clean observation read by the actor. "observation".
            perturbed_observation (NestedKey): the attacked observation s~ written by the
                loss-side attack. "observation_perturbed".
        """

        observation: NestedKey = "observation"
        perturbed_observation: NestedKey = "observation_perturbed"

    default_keys = _AcceptedKeys
    out_keys = ["loss_actor", "loss_qvalue", "loss_lambda", "lambda", "f_mean",
                "state_action_value_actor", "pred_value", "target_value"]

    def __init__(self, actor_network, qvalue_network, *, beta: float = 0.1,
                 lambda_init: float = 1.0, lambda_min: float = 1e-4, lambda_max: float = 1e4,
                 loss_function: str = "l2", **td3_kwargs):
        if not (isinstance(beta, (int, float)) and beta >= 0 and math.isfinite(beta)):
            raise ValueError(f"beta must be a finite number >= 0, got {beta!r}")
        if not (0 < lambda_min <= lambda_init <= lambda_max):
            raise ValueError(
                f"need 0 < lambda_min <= lambda_init <= lambda_max, got "
                f"{lambda_min!r}, {lambda_init!r}, {lambda_max!r}")
        super().__init__(actor_network, qvalue_network, loss_function=loss_function,
                         **td3_kwargs)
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

    def _actor(self, tensordict: TensorDictBase) -> torch.Tensor:
        with self.actor_network_params.to_module(self.actor_network, preserve_module_state=False):
            out = self.actor_network(tensordict.select(*self.actor_network.in_keys, strict=False))
        return out.get(self.tensor_keys.action)

    def policy_divergence(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """``(pi(s||g), f)`` with ``f = ||pi(s||g) - pi(s~||g)||_2`` per sample (Eq. 4)."""
        keys = self.tensor_keys
        if keys.perturbed_observation not in tensordict.keys(True):
            raise KeyError(
                f"RGCACLoss: the batch has no perturbed observation under "
                f"{keys.perturbed_observation!r}; run a loss-side attack on the batch first "
                f"(or set_keys(perturbed_observation=...))")
        action = self._actor(tensordict)
        perturbed = tensordict.select(*self.actor_network.in_keys, strict=False).clone(False)
        perturbed.set(keys.observation, tensordict.get(keys.perturbed_observation))
        action_perturbed = self._actor(perturbed)
        f = torch.linalg.vector_norm(action - action_perturbed, dim=-1)  # Eq. 4
        return action, f

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        action, f = self.policy_divergence(tensordict)
        q_in = tensordict.select(*self.qvalue_network.in_keys, strict=False).clone(False)
        q_in.set(self.tensor_keys.action, action)
        q = self._vmap_qvalue_network00(
            q_in.expand(self.num_qvalue_nets, *q_in.batch_size),
            self._cached_detach_qvalue_network_params,
        ).get(self.tensor_keys.state_action_value).squeeze(-1)
        q_avg = q.mean(0)                                      # Eq. 24
        loss_actor = (-q_avg + self.lambda_ * f).mean()        # -J_a, Eq. 25
        metadata = {"f": f.detach(), "state_action_value_actor": q.detach()}
        return loss_actor, metadata

    def lambda_loss_from_f(self, f: torch.Tensor) -> tuple[torch.Tensor, dict]:
        """Eq. 26 as ``log_lambda * (beta - mean f)`` with ``f`` detached."""
        f_mean = f.detach().mean()
        loss_lambda = self.log_lambda * (self.beta - f_mean)    # Eq. 26 (log-parameterised)
        return loss_lambda, {"f_mean": f_mean}

    def lambda_loss(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        with torch.no_grad():
            _, f = self.policy_divergence(tensordict)
        return self.lambda_loss_from_f(f)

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


class RGCACOptimizationStepper(FusedTD3OptimizationStepper):
    """Algorithm 2, lines 15-17: critic step every call; actor and lambda steps every
    ``policy_update_delay`` calls (the dual step reuses the f computed by the actor step).

    The dual step (Eq. 26) is done here when ``optimizer_lambda`` is given; with
    ``optimizer_lambda=None`` the stepper only keeps the actor step's f for a
    :class:`DualVariableStep` Trainer hook (what the RGCRL recipe does). Both give the same
    parameters (tested).

    ``fused`` (``"auto"`` by default) computes the same losses on the loss's weight tensors
    (:mod:`rgcrl_trl.objectives.fused`: batched twin critics, inputs normalised once, the
    clean and perturbed actor passes in one batch) when the loss's networks are the
    project's; ``False`` always runs the loss's TensorDict methods. Both give the same
    numbers up to float rounding (``tests/test_fused.py``).
    """

    def __init__(self, optimizer_actor, optimizer_critic, optimizer_lambda=None, *,
                 policy_update_delay: int = 2, zero_grad_set_to_none: bool = True,
                 fused="auto"):
        super().__init__(optimizer_actor, optimizer_critic,
                         policy_update_delay=policy_update_delay,
                         zero_grad_set_to_none=zero_grad_set_to_none, fused=fused)
        self.optimizer_lambda = optimizer_lambda
        self._last_actor_metrics: dict = {}  # reported on critic-only steps (stable keys)
        self.pending_f: torch.Tensor | None = None  # the last actor step's f, for the hook

    def state_dict(self) -> dict:
        sd = super().state_dict()
        if self.optimizer_lambda is not None:
            sd["optimizer_lambda"] = self.optimizer_lambda.state_dict()
        return sd

    def load_state_dict(self, state_dict: dict) -> None:
        super().load_state_dict(state_dict)
        if self.optimizer_lambda is not None:
            self.optimizer_lambda.load_state_dict(state_dict["optimizer_lambda"])

    def core(self, loss) -> FusedTD3 | None:
        core = super().core(loss)
        if core is not None and loss.tensor_keys.observation != core.obs_key:
            if self.fused is True:
                raise Unsupported("fused path: RGCACLoss's observation key is not the actor's")
            self._core = core = None
        return core

    def step(self, trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        loss = trainer.loss_module
        core = self.core(loss)
        fused = core is not None and core.supports(sub_batch)
        self._update_counter += 1
        none = self.zero_grad_set_to_none
        if fused:
            obs_n, goal_n = core.inputs(sub_batch)
            q_loss, current, _ = core.value_loss(sub_batch, obs_n, goal_n)  # Eq. 14
            pred_value = current.detach().mean()
        else:
            q_loss, q_meta = loss.value_loss(sub_batch)                      # Eq. 14
            pred_value = q_meta["pred_value"].mean()
        # neither path calls the loss module's forward: NonFiniteGuard names a non-finite
        # loss term from these
        self.last_losses = {"loss_qvalue": q_loss.detach()}
        q_loss.backward()
        self.optimizer_critic.step()
        self.optimizer_critic.zero_grad(set_to_none=none)
        out = {"loss_qvalue": q_loss.detach(), "pred_value": pred_value}
        if self._update_counter % self.policy_update_delay == 0:
            if fused:
                actor_loss, actor_meta = fused_actor_loss(core, loss, sub_batch, obs_n, goal_n)
            else:
                actor_loss, actor_meta = loss.actor_loss(sub_batch)       # Eq. 25
            self.last_losses["loss_actor"] = actor_loss.detach()
            actor_loss.backward()
            self.optimizer_actor.step()
            self.optimizer_actor.zero_grad(set_to_none=none)
            f = actor_meta["f"].detach()
            lambda_loss, lambda_meta = loss.lambda_loss_from_f(f)  # Eq. 26
            if self.optimizer_lambda is not None:
                lambda_loss.backward()
                self.optimizer_lambda.step()
                self.optimizer_lambda.zero_grad(set_to_none=none)
            else:
                self.pending_f = f  # DualVariableStep steps lambda after this learning step
            self._last_actor_metrics = {
                "loss_actor": actor_loss.detach(), "loss_lambda": lambda_loss.detach(),
                "f_mean": lambda_meta["f_mean"],
                "q_actor": actor_meta["state_action_value_actor"].mean()}
        zero = torch.zeros(())  # before the first actor step only
        for key in ("loss_actor", "loss_lambda", "f_mean", "q_actor"):
            out[key] = self._last_actor_metrics.get(key, zero)
        out["lambda"] = loss.lambda_
        return TensorDict(out, [])


def fused_actor_loss(core: FusedTD3, loss: RGCACLoss, batch: TensorDictBase, obs_n, goal_n):
    """:meth:`RGCACLoss.actor_loss` on the weight tensors (Eq. 4, 24, 25); the clean and the
    perturbed observation go through the actor as one batch of ``2B``."""
    key = loss.tensor_keys.perturbed_observation
    perturbed = batch.get(key, None)
    if perturbed is None:
        raise KeyError(f"RGCACLoss: the batch has no perturbed observation under {key!r}; run "
                       f"a loss-side attack on the batch first "
                       f"(or set_keys(perturbed_observation=...))")
    obs_p_n = core.normalize_obs(perturbed)
    both = core.pi(core.actor, core.scale, core.bias, torch.cat([obs_n, obs_p_n]),
                   torch.cat([goal_n, goal_n]))
    action, action_perturbed = both.chunk(2)
    f = torch.linalg.vector_norm(action - action_perturbed, dim=-1)         # Eq. 4
    q = core.q(_detached(core.critic), core.inv_scale, obs_n, goal_n, action)  # [Z, B]
    q_avg = q.mean(0)                                                      # Eq. 24
    loss_actor = (-q_avg + loss.lambda_ * f).mean()                        # -J_a, Eq. 25
    return loss_actor, {"f": f.detach(), "state_action_value_actor": q.detach()}


class DualVariableStep(TrainerHookBase):
    """Trainer hook: the dual step of Eq. 26 after each learning step that updated the actor.

    Registered on ``post_optim``; reads the f of that actor step from the
    :class:`RGCACOptimizationStepper` (built with ``optimizer_lambda=None``), minimises
    ``log_lambda * (beta - mean f)`` with ``optimizer`` (lr ``l_lambda``), and does nothing
    after critic-only steps. Its optimiser state is checkpointed with the trainer.
    """

    def __init__(self, loss: RGCACLoss, stepper: RGCACOptimizationStepper,
                 optimizer: torch.optim.Optimizer, zero_grad_set_to_none: bool = True):
        if stepper.optimizer_lambda is not None:
            raise ValueError("the stepper already steps lambda (optimizer_lambda is set): "
                             "build it with optimizer_lambda=None to use DualVariableStep")
        self.loss, self.stepper, self.optimizer = loss, stepper, optimizer
        self.zero_grad_set_to_none = zero_grad_set_to_none

    def __call__(self) -> None:
        f, self.stepper.pending_f = self.stepper.pending_f, None
        if f is None:
            return
        lambda_loss, _ = self.loss.lambda_loss_from_f(f)  # Eq. 26
        lambda_loss.backward()
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=self.zero_grad_set_to_none)

    def state_dict(self) -> dict:
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.optimizer.load_state_dict(state_dict["optimizer"])

    def register(self, trainer, name: str = "dual_variable_step"):
        trainer.register_op("post_optim", self)
        trainer.register_module(name, self)

