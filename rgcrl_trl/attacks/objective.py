"""The attack objective ``f`` of the paper, Eq. 4: the policy's divergence under a perturbation.

``f(Delta, s, g, pi) = || pi(s || g) - pi(s~ || g) ||_2`` per sample, where ``pi(s || g)`` is
the policy on the *clean* observation and ``pi(s~ || g)`` the same policy on the perturbed one
(goal unchanged). The paper uses the same quantity as its robustness metric (Sec. IV-C, Fig. 6,
Table II) and inside the actor's constraint (Eq. 12, 25).

:class:`PolicyDivergence` evaluates it for a batch of any leading shape. It differentiates
through whatever the caller does not detach: the attacks pass a detached clean action and
differentiate w.r.t. the perturbation only; a loss may call it with gradients flowing into the
policy's parameters (both terms).

What it does not do: it does not perturb anything itself (see :mod:`.perturbation`), it does
not sample from a stochastic policy (calls run under ``exploration_type``, deterministic by
default: a SAC actor is evaluated at its mode), and it assumes the policy treats the samples
of a batch independently (no batch norm across samples).
"""
from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs.utils import ExplorationType, set_exploration_type

__all__ = ["PolicyDivergence", "action_divergence"]


def action_divergence(action: torch.Tensor, action_perturbed: torch.Tensor) -> torch.Tensor:
    """Eq. 4 on two actions: ``||pi(s||g) - pi(s~||g)||_2`` over the last dimension."""
    return torch.linalg.vector_norm(action - action_perturbed, dim=-1)


class PolicyDivergence:
    """``f = ||pi(s||g) - pi(s~||g)||_2`` (Eq. 4) for a TensorDict policy.

    Args:
        policy: a ``TensorDictModuleBase`` reading the observation key(s) and the goal and
            writing ``action_key``. It is held, not owned (not registered as a submodule).
        action_key: the policy's action entry (default ``"action"``).
        exploration_type: exploration mode of every policy call (default deterministic).

    Call ``divergence(tensordict, perturbed)`` with ``perturbed`` a mapping from observation
    key to its perturbed value (same shape as in ``tensordict``); returns ``f`` with the
    tensordict's leading shape (the obs tensor's shape minus its feature dim).
    ``n_policy_calls`` counts batched policy evaluations (one per call of :meth:`action`).

    Example:
        >>> f = PolicyDivergence(actor)
        >>> f(td, {"observation": td["observation"] + 0.01})  # doctest: +SKIP
    """

    def __init__(self, policy: TensorDictModuleBase, action_key: NestedKey = "action",
                 exploration_type: ExplorationType = ExplorationType.DETERMINISTIC):
        self.policy = policy
        self.action_key = unravel_key(action_key)
        self.exploration_type = exploration_type
        self.n_policy_calls = 0
        # A plain TensorDictModule writing only the action is called on its tensors directly
        # (same module forward, no tensordict built per call: the attacks call it J or I
        # times per batch).
        self._direct = (type(policy) is TensorDictModule and policy._kwargs is None
                        and policy.method is None and not policy.method_kwargs
                        and [unravel_key(k) for k in policy.out_keys] == [self.action_key])

    @property
    def in_keys(self) -> list[NestedKey]:
        return [unravel_key(k) for k in self.policy.in_keys]

    def action(self, tensordict: TensorDictBase,
               perturbed: Mapping[NestedKey, torch.Tensor] | None = None) -> torch.Tensor:
        """``pi(s||g)``, or ``pi(s~||g)`` with the observation entries replaced by ``perturbed``.

        Reads only the policy's in_keys; ``tensordict`` is not modified.
        """
        if self._direct:
            perturbed = perturbed or {}
            inputs = [perturbed[k] if k in perturbed else tensordict.get(k) for k in self.in_keys]
            self.n_policy_calls += 1
            with set_exploration_type(self.exploration_type):
                return self.policy.module(*inputs)
        td = tensordict.select(*self.in_keys, strict=True).copy()
        if perturbed:
            for key, value in perturbed.items():
                td.set(key, value)
        self.n_policy_calls += 1
        with set_exploration_type(self.exploration_type):
            out = self.policy(td)
        return out.get(self.action_key)

    def __call__(self, tensordict: TensorDictBase, perturbed: Mapping[NestedKey, torch.Tensor],
                 clean_action: torch.Tensor | None = None) -> torch.Tensor:
        if clean_action is None:
            clean_action = self.action(tensordict)
        return action_divergence(clean_action, self.action(tensordict, perturbed))
