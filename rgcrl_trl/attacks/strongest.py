"""The strongest attack we have: per state, the largest ``f`` (Eq. 4) over a pool of attacks.

Robustness is claimed against the strongest attack available, not only the one a method
trains with (SA-DDPG, Zhang et al. 2020, reports the minimum reward over its attack zoo). Every
member searches the same perturbation set (Eq. 5), so the per-state best is feasible too.
The default pool, all at the given budget:

* ``whitebox``: the vertex (Frank-Wolfe) white-box, 3 steps from 4 random starts;
* ``vertex``: exact enumeration of every vertex of both balls (the optimum for a locally
  linear policy);
* ``pgd``: projected gradient ascent on ``(Delta^m, Delta^a)``, 10 steps of the whole budget
  (``step_rule="normalized"``, ``step_size=1``, projected every step), for policies that
  are not linear inside the ball;
* ``random_search`` / ``random_vertex_search``: best of 20 uniform draws inside the balls /
  among their vertices (gradient-free: a defence that masks gradients does not escape them);
* ``blackbox``: Algorithm 1 (GP + UCB), 10 queries.

After a call, ``last_member_f`` maps each member's name to its ``f`` per state and
``last_choice`` holds the index (in ``members`` order) of the member picked per state.

What it does not do: it is not adaptive across steps (each call is independent), it does
not include a learned adversary (an RL policy trained to make the victim fail), and its cost
is the sum of its members' (on Push the vertex enumeration is 1296 policy rows per state).
"""
from __future__ import annotations

import torch

from .base import DeltaAttack

__all__ = ["StrongestAttack", "default_members"]


def default_members(policy, delta_m: float, delta_a: float, generator: torch.Generator,
                    keys="observation") -> dict[str, DeltaAttack]:
    """The default pool (module docstring), all drawing from ``generator``."""
    from .blackbox import BlackBoxAttack
    from .noise import RandomAttack
    from .vertex import VertexAttack
    from .whitebox import WhiteBoxAttack

    kw = dict(delta_m=delta_m, delta_a=delta_a, keys=keys, generator=generator)
    return {
        "whitebox": WhiteBoxAttack(policy, steps=3, restarts=4, **kw),
        "vertex": VertexAttack(policy, **kw),
        "pgd": WhiteBoxAttack(policy, steps=10, step_rule="normalized", step_size=1.0,
                              project_every_step=True, **kw),
        "random_search": RandomAttack(policy, n_samples=20, **kw),
        "random_vertex_search": RandomAttack(policy, n_samples=20, vertices=True, **kw),
        "blackbox": BlackBoxAttack(policy, iterations=10, **kw),
    }


class StrongestAttack(DeltaAttack):
    """Per state, the member attack with the largest ``f`` (see the module docstring).

    Args:
        policy, delta_m, delta_a: see :class:`~rgcrl_trl.attacks.base.DeltaAttack`.
        members: ``{name: DeltaAttack}`` on the same policy and perturbation set (default:
            :func:`default_members`, sharing this attack's generator).
    """

    def __init__(self, policy, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 members: dict[str, DeltaAttack] | None = None, **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
        if members is None:
            members = default_members(policy, self.perturbation.delta_m,
                                      self.perturbation.delta_a, self.generator,
                                      keys=self.perturbation.keys)
        if not members:
            raise ValueError("members must hold at least one attack")
        P = self.perturbation
        for name, m in members.items():
            if not isinstance(m, DeltaAttack):
                raise TypeError(f"member {name!r} is a {type(m).__name__}, not a DeltaAttack")
            if m.policy is not policy:
                raise ValueError(f"member {name!r} attacks another policy object")
            Q = m.perturbation
            if (Q.delta_m, Q.delta_a, Q.keys) != (P.delta_m, P.delta_a, P.keys):
                raise ValueError(f"member {name!r} searches {Q}, not {P}")
        self.members = torch.nn.ModuleDict(members)   # parameter-free submodules
        self.last_member_f: dict[str, torch.Tensor] = {}
        self.last_choice: torch.Tensor | None = None

    @property
    def n_policy_calls(self) -> int:
        return self.objective.n_policy_calls + sum(m.n_policy_calls
                                                   for m in self.members.values())

    def _search(self, flat, obs, clean_action, dims):
        deltas, fs = [], []
        for name, member in self.members.items():
            d = member._search(flat, obs, clean_action, dims)
            with torch.no_grad():
                f = self._f(flat, obs, d, dims, clean_action)
            deltas.append(d)
            fs.append(f)
            self.last_member_f[name] = f.detach()
        f = torch.stack(fs)                                     # (M, N)
        choice = f.argmax(0)
        self.last_choice = choice
        return torch.stack(deltas)[choice, torch.arange(f.shape[1], device=f.device)]
