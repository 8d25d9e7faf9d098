"""Exact vertex enumeration of the perturbation set: the reference optimum of Eq. 5.

``f`` (Eq. 4) of a *linear* policy is a norm of a linear function of ``Delta - Delta_bar``,
hence convex, and the maximum of a convex function over a polytope is reached at one of its
vertices. The feasible set of Eq. 5 is a product of L1 balls (one multiplicative and one
additive ball per perturbed key); its vertices are the tuples of one vertex per ball, and a
vertex of an L1 ball of radius ``r`` in ``d`` dimensions puts the whole budget on one
coordinate: ``+-r e_i``, ``2d`` of them. :class:`VertexAttack` evaluates ``f`` at *every*
tuple, ``prod_b 2 d_b`` of them per state (``(2 * 6)^2 = 144`` on Reach, ``(2 * 18)^2 = 1296``
on Push, ``(2 * 19)^2 = 1444`` on PickAndPlace), in batched policy calls, and returns the best one.

For a policy that is linear over the budget this is the exact maximiser; for a ReLU network
on budgets as small as ours it is exact up to the curvature inside one ball, and it is always
a feasible attack whatever the policy. It is the reference every other attack is measured
against (``docs/attacks.md``: mean f as a fraction of this optimum) and a member of the
``strongest`` attack of the evaluation.

What it does not do: it never looks at interior points (a policy that is strongly nonlinear
inside the ball can have a larger ``f`` there: use :class:`~.pgd.PGDAttack` or the white-box
from several starts beside it), and its cost grows with the product of the balls' sizes
(``max_vertices`` guards against an accidental blow-up with several perturbed keys).
"""
from __future__ import annotations

import itertools

import torch

from .base import DeltaAttack

__all__ = ["VertexAttack", "ball_vertices"]


def ball_vertices(d: int, radius: float, *, device=None, dtype=torch.float32) -> torch.Tensor:
    """The ``2 d`` vertices ``+-radius e_i`` of an L1 ball, shape ``(2 d, d)``; for
    ``radius == 0`` the single point 0, shape ``(1, d)``."""
    if radius == 0:
        return torch.zeros(1, d, device=device, dtype=dtype)
    eye = torch.eye(d, device=device, dtype=dtype) * radius
    return torch.cat([eye, -eye], 0)


class VertexAttack(DeltaAttack):
    """``argmax f`` over every vertex of the perturbation set (see the module docstring).

    Args:
        policy, delta_m, delta_a: see :class:`~rgcrl_trl.attacks.base.DeltaAttack`.
        chunk: vertices evaluated per batched policy call, per state (default 256).
        max_vertices: refuse sets with more vertices per state than this (default 200_000).

    After a call ``last_f`` holds the best ``f`` per state.
    """

    def __init__(self, policy, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 chunk: int = 256, max_vertices: int = 200_000, **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
        for name, v in (("chunk", chunk), ("max_vertices", max_vertices)):
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"{name} must be an int >= 1, got {v!r}")
        self.chunk, self.max_vertices = chunk, max_vertices
        self.last_f: torch.Tensor | None = None

    def vertices(self, dims, device=None) -> torch.Tensor:
        """Every vertex of the set as a flat ``delta``, shape ``(V, size)``."""
        per_block = [ball_vertices(b.stop - b.start, b.radius, device=device)
                     for b in self.perturbation.blocks(dims)]
        count = 1
        for v in per_block:
            count *= v.shape[0]
        if count > self.max_vertices:
            raise ValueError(f"the perturbation set has {count} vertices per state, more than "
                             f"max_vertices={self.max_vertices}")
        index = torch.tensor(list(itertools.product(*[range(v.shape[0]) for v in per_block])),
                             device=device)
        return torch.cat([v[index[:, k]] for k, v in enumerate(per_block)], -1)

    def _search(self, flat, obs, clean_action, dims):
        n, dev = flat.shape[0], flat.device
        verts = self.vertices(dims, dev)                          # (V, size)
        best_f = torch.full((n,), -1.0, device=dev)
        best = torch.zeros(n, verts.shape[-1], device=dev)
        rep = flat.unsqueeze(0)                                   # (1, N) view
        with torch.no_grad():
            for start in range(0, verts.shape[0], self.chunk):
                v = verts[start:start + self.chunk]               # (c, size)
                c = v.shape[0]
                big = rep.expand(c, n).reshape(c * n)
                big_obs = {k: x.unsqueeze(0).expand(c, *x.shape).reshape(c * n, -1)
                           for k, x in obs.items()}
                delta = v.unsqueeze(1).expand(c, n, -1).reshape(c * n, -1)
                ca = clean_action.unsqueeze(0).expand(c, *clean_action.shape).reshape(c * n, -1)
                f = self._f(big, big_obs, delta, dims, ca).reshape(c, n)
                fmax, i = f.max(0)
                better = fmax > best_f
                best_f = torch.where(better, fmax, best_f)
                best = torch.where(better.unsqueeze(-1), v[i], best)
        self.last_f = best_f
        return best
