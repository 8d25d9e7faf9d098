"""Critic-guided attack of Pattanaik et al. (2018), used to train the RDDPG-HER baseline.

Not one of the paper's equations: the attack of its RDDPG baseline ([32], "Robust deep
reinforcement learning with adversarial attacks", AAMAS 2018). It lowers the critic's value
of the action the policy picks from the perturbed observation, at the *clean* state:

    min_Delta  Q(s, pi(s~ || g), g)        s~ = Delta^m * s + Delta^a,   Delta in Eq. 5's set

so the RDDPG-HER agent trains against the same budget as RGCRL. ``steps`` [10] projected
gradient-descent steps on ``Delta`` from ``Delta_bar`` (no random start by default: unlike
``f``, ``Q(s, pi(s~))`` is differentiable at ``Delta_bar``), projected exactly onto the budget
after every step. Step rule as in :mod:`.whitebox`: ``step_rule="paper"`` is a plain gradient
step with learning rate ``eta = 0.01`` (Table I, "attacker's learning rate") in raw units;
the default ``"normalized"`` moves ``step_size`` [0.25] of the budget (L1) per step along the
gradient, independent of the units; ``"frank_wolfe"`` jumps to the vertex of each ball that
lowers the linearised Q most and keeps the lowest iterate (as the white-box's vertex rule).

What it does not do: Pattanaik et al. take one gradient direction and sample the step length
(picking the one with the lowest Q); we iterate instead, and return the last iterate. The
critic is called as given: pass a module that carries the *current* critic parameters (a
TorchRL loss keeps them functionally, e.g. ``loss.qvalue_network_params``; select one head of
twin critics). Neither the policy's nor the critic's parameters receive gradients.
"""
from __future__ import annotations

import torch
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key

from .base import DeltaAttack

__all__ = ["CriticAttack"]

STEP_RULES = ("frank_wolfe", "normalized", "paper")


class CriticAttack(DeltaAttack):
    """Pattanaik et al. (2018): projected descent of ``Q(s, pi(s~))`` over ``Delta``.

    Args:
        policy, delta_m, delta_a: see :class:`~rgcrl_trl.attacks.base.DeltaAttack`.
        critic: TensorDict critic reading the observation, goal and ``action_key``, writing
            ``value_key`` (default ``"state_action_value"``); held, not registered.
        steps, eta, step_rule, step_size, random_start: see the module docstring.
    """

    def __init__(self, policy, critic: TensorDictModuleBase, delta_m: float = 0.05,
                 delta_a: float = 0.01, *, steps: int = 10, eta: float = 0.01,
                 step_rule: str = "normalized", step_size: float = 0.25,
                 random_start: bool = False, value_key: NestedKey = "state_action_value",
                 **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
        if not TensorDictModuleBase.is_tdmodule_compatible(critic):
            raise TypeError(f"critic must be a TensorDict module, got {type(critic).__name__}")
        if not (isinstance(steps, int) and steps >= 0):
            raise ValueError(f"steps must be an int >= 0, got {steps!r}")
        if step_rule not in STEP_RULES:
            raise ValueError(f"step_rule must be one of {STEP_RULES}, got {step_rule!r}")
        self.__dict__["critic"] = critic
        self.value_key = unravel_key(value_key)
        critic_in = [unravel_key(k) for k in critic.in_keys if unravel_key(k) != self.action_key]
        self.critic_in_keys = critic_in
        self.in_keys = list(dict.fromkeys([*self.in_keys, *critic_in]))
        self.steps, self.eta, self.step_rule = steps, float(eta), step_rule
        self.step_size, self.random_start = float(step_size), bool(random_start)
        self.needs_clean_action = False

    def q_value(self, flat, obs, delta, dims) -> torch.Tensor:
        """``Q(s, pi(s~ || g), g)`` per sample, differentiable w.r.t. ``delta``."""
        action = self.objective.action(flat, self.perturbation.apply(obs, delta, dims))
        td = flat.select(*self.critic_in_keys).copy()
        td.set(self.action_key, action)
        return self.critic(td).get(self.value_key).reshape(flat.shape[0], -1).sum(-1)

    def _search(self, flat, obs, clean_action, dims):
        P, n, dev = self.perturbation, flat.shape[0], flat.device
        rvec = P.radius_vector(dims, dev)
        delta = (P.sample(n, dims, generator=self.generator, device=dev) if self.random_start
                 else P.zeros(n, dims, device=dev))
        if self.step_rule == "frank_wolfe":   # vertex steps down Q, the lowest iterate kept
            best, best_q = delta, torch.full((n,), float("inf"), device=dev)
            for _ in range(self.steps):
                d = delta.detach().requires_grad_(True)
                q = self.q_value(flat, obs, d, dims)
                (grad,) = torch.autograd.grad(q.sum(), d)
                with torch.no_grad():
                    lower = q < best_q
                    best = torch.where(lower.unsqueeze(-1), d, best)
                    best_q = torch.where(lower, q, best_q)
                    delta = P.vertex_oracle(-grad, dims)
            with torch.no_grad():
                q = self.q_value(flat, obs, delta, dims)
                best = torch.where((q < best_q).unsqueeze(-1), delta, best)
            return best.detach()
        for _ in range(self.steps):
            d = delta.detach().requires_grad_(True)
            (grad,) = torch.autograd.grad(self.q_value(flat, obs, d, dims).sum(), d)
            with torch.no_grad():
                if self.step_rule == "normalized":
                    gn = P.block_expand(P.block_sum(grad.abs(), dims).clamp_min(1e-20), dims)
                    lr = self.step_size * rvec / gn
                else:
                    lr = self.eta
                delta = P.project(d.detach() - lr * grad, dims)   # descent on Q, then project
        return delta.detach()
