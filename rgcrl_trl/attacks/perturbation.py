"""The perturbation set of the paper (Sec. III-A, Eq. 4-5) and an exact L1-ball projection.

A perturbation ``Delta = [Delta^m, Delta^a]`` acts element-wise on the raw observation:
``s~ = Delta^m * s + Delta^a`` (Eq. 4). The reference is ``Delta_bar = (1, 0)`` (no change)
and the budget is one L1 ball per part and per sample (Eq. 5, read with its two bounds)::

    ||Delta^m - 1||_1 <= delta^m        ||Delta^a||_1 <= delta^a

where the norm runs over the observation's feature dimension. Internally a perturbation is
stored as its *deviation* from the reference, one flat tensor per sample::

    delta = [Delta^m_k1 - 1, Delta^a_k1, Delta^m_k2 - 1, Delta^a_k2, ...]

one multiplicative and one additive block per perturbed key ``k`` (default: ``observation``
only). Each block has its own ball: with several keys the budgets apply per key, not jointly.

:func:`project_l1_ball` is the exact Euclidean projection onto an L1 ball (Michelot 1986, "A
finite algorithm for finding the projection of a point onto the canonical simplex of R^n"),
batched over any leading shape, and the only one in the package. :func:`sample_l1_ball` draws uniformly inside (or on) a ball.

What this module does not do: it does not normalise observations (budgets are in the env's raw
units, so they mean different things for position and velocity features), it does not touch
the goal, and it does not clip the perturbed observation to the observation spec's box.
Feasibility is exact up to float rounding: the projection works in float64 and rescales
into the ball, so the projected L1 norm exceeds the radius by at most a relative ~1e-7 (the
cast back to float32), whatever the scale of the input (tested with far-away inputs).
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import torch
from tensordict.utils import NestedKey, unravel_key

__all__ = ["PerturbationSet", "Block", "project_l1_ball", "sample_l1_ball", "sample_l1_vertices",
           "check_budget"]


def check_budget(name: str, value) -> float:
    """Return ``value`` as a float, or raise ``ValueError`` naming it if negative/non-finite."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}") from None
    if not math.isfinite(v) or v < 0:
        raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
    return v


def project_l1_ball(x: torch.Tensor, radius: float | torch.Tensor) -> torch.Tensor:
    """Exact Euclidean projection of ``x`` onto ``{y : ||y||_1 <= radius}`` along the last dim.

    Batched: ``x`` has shape ``(*batch, d)``; ``radius`` is a float or a tensor broadcastable
    to ``batch``. Points already inside are returned unchanged; ``radius == 0`` gives zeros.
    A non-finite ``x`` or ``radius`` raises ``ValueError``.
    The one L1 projection of the package (the attacks' final projections, the black-box's
    local candidates): ``w_i = sign(x_i) max(|x_i| - theta, 0)`` with ``theta`` found by
    Michelot's (1986) fixed point (:func:`_project_outside`).
    """
    if x.shape[-1] == 0:
        return x.clone()
    if not bool(torch.isfinite(x).all()):
        raise ValueError("project_l1_ball: x holds non-finite values (inf or nan); the "
                         "projection of such a point is undefined")
    radius = torch.as_tensor(radius, dtype=x.dtype, device=x.device)
    if not torch.isfinite(radius).all() or (radius < 0).any():
        raise ValueError(f"radius must be finite and >= 0, got {radius}")
    radius = radius.expand(x.shape[:-1])
    outside = x.abs().sum(-1) > radius
    if not bool(outside.any()):
        return x.clone()
    out = x.clone()
    out[outside] = _project_outside(x[outside], radius[outside])
    return out


def _project_outside(x: torch.Tensor, radius: torch.Tensor) -> torch.Tensor:
    """The projection of rows ``(M, d)`` with ``||x||_1 > radius``, by Michelot's fixed point.

    ``theta`` is the mean excess over ``r`` of the entries above the current ``theta``; the
    active set only shrinks, so it stops after at most ``d`` passes (2-4 on the attacks'
    dimensions) at the exact threshold. It needs no sort, which made it faster than Duchi et
    al.'s (2008) sort on these small dimensions.

    In float64, then scaled back inside: ``theta = (sum - r) / k`` cancels ``r`` against the
    large magnitudes, so in float32 a far-away ``x`` (``|x| ~ 100``, ``r = 0.002``) came out
    0.7 % outside the ball. The final rescale makes ``||w||_1 <= r`` up to one rounding of the
    cast back.
    """
    dtype = x.dtype
    x = x.to(torch.float64)
    r = radius.to(torch.float64).unsqueeze(-1)
    a = x.abs()
    theta = (a.sum(-1, keepdim=True) - r) / a.shape[-1]
    active = a > theta
    for _ in range(a.shape[-1]):
        theta = (torch.where(active, a, 0).sum(-1, keepdim=True) - r) / \
            active.sum(-1, keepdim=True).clamp_min(1)
        now = a > theta
        if torch.equal(now, active):
            break
        active = now
    w = (a - theta).clamp_min_(0)
    norm = w.sum(-1, keepdim=True)
    w = w * torch.where(norm > r, r / norm.clamp_min(torch.finfo(torch.float64).tiny),
                        torch.ones_like(norm))
    w = torch.where(r == 0, torch.zeros_like(w), w)
    return w.copysign_(x).to(dtype)


def sample_l1_ball(shape: Sequence[int], d: int, radius: float | torch.Tensor, *,
                   generator: torch.Generator | None = None, boundary: bool = False,
                   dtype=torch.float32, device=None) -> torch.Tensor:
    """Draw ``(*shape, d)`` points uniformly inside (``boundary=False``) or on an L1 ball.

    Uniform in the ball: ``(E_1..E_d) / (E_1 + .. + E_{d+1})`` with ``E_i ~ Exp(1)`` is uniform
    in the simplex ``{x >= 0, sum x <= 1}``; independent random signs make it uniform in the
    cross-polytope. On the boundary the normaliser omits ``E_{d+1}``.
    """
    shape = tuple(shape)
    gdev = generator.device if generator is not None else device
    u = torch.rand(*shape, 2 * d + 1, generator=generator, device=gdev, dtype=dtype)
    e = -torch.log1p(-u[..., : d + 1])  # Exp(1), finite since u < 1
    denom = e[..., :d].sum(-1, keepdim=True) if boundary else e.sum(-1, keepdim=True)
    mag = e[..., :d] / denom.clamp_min(torch.finfo(dtype).tiny)
    signed = torch.where(u[..., d + 1:] < 0.5, -mag, mag)
    radius = torch.as_tensor(radius, dtype=dtype, device=gdev)
    out = signed * (radius.unsqueeze(-1) if radius.ndim else radius)
    return out.to(device=device if device is not None else gdev)


def sample_l1_vertices(shape: Sequence[int], d: int, radius: float | torch.Tensor, *,
                       generator: torch.Generator | None = None, dtype=torch.float32,
                       device=None) -> torch.Tensor:
    """Draw ``(*shape, d)`` vertices ``+-radius e_i`` of an L1 ball, uniformly among the
    ``2 d``: the whole budget on one random coordinate, with a random sign."""
    shape = tuple(shape)
    gdev = generator.device if generator is not None else device
    u = torch.rand(*shape, 2, generator=generator, device=gdev, dtype=dtype)
    i = (u[..., 0] * d).long().clamp_max_(d - 1)
    sign = torch.where(u[..., 1] < 0.5, -1.0, 1.0).to(dtype)
    radius = torch.as_tensor(radius, dtype=dtype, device=gdev)
    out = torch.zeros(*shape, d, dtype=dtype, device=gdev)
    out.scatter_(-1, i.unsqueeze(-1), (sign * radius).unsqueeze(-1).expand(*shape, 1))
    return out.to(device=device if device is not None else gdev)


@dataclass(frozen=True)
class Block:
    """One L1 ball of the flat perturbation: ``kind`` is ``"m"`` (Delta^m - 1) or ``"a"``."""

    key: NestedKey
    kind: str
    start: int
    stop: int
    radius: float


class PerturbationSet:
    """The set ``||Delta^m - 1||_1 <= delta_m``, ``||Delta^a||_1 <= delta_a`` (Eq. 5).

    Args:
        delta_m: multiplicative budget ``delta^m`` (unitless), ``>= 0``.
        delta_a: additive budget ``delta^a`` (raw observation units), ``>= 0``.
        keys: the observation key(s) perturbed (default ``"observation"``; a str or tuple is one
            key, a list is several); each carries one feature dimension (the last) and gets
            its own pair of balls.

    A perturbation is a flat tensor ``delta`` of shape ``(N, 2 * sum(d_k))`` holding the
    deviation from the reference ``Delta_bar = (1, 0)`` (see the module docstring).
    ``blocks(dims)`` describes its layout for the feature sizes ``dims`` of the keys.

    Example:
        >>> P = PerturbationSet(delta_m=0.1, delta_a=0.05)
        >>> d = P.sample(4, (6,), generator=torch.Generator().manual_seed(0))
        >>> bool(P.is_feasible(d, (6,)).all())
        True
    """

    def __init__(self, delta_m: float = 0.05, delta_a: float = 0.01,
                 keys: Sequence[NestedKey] | NestedKey = "observation"):
        self.delta_m = check_budget("delta_m", delta_m)
        self.delta_a = check_budget("delta_a", delta_a)
        if isinstance(keys, (str, tuple)):  # one (possibly nested) key, torchrl convention
            keys = [keys]
        keys = [unravel_key(k) for k in keys]
        if not keys:
            raise ValueError("keys must name at least one observation key")
        if len(set(keys)) != len(keys):
            raise ValueError(f"keys must be distinct, got {keys}")
        self.keys = keys

    # ------------------------------------------------------------------ layout
    @property
    def is_zero(self) -> bool:
        """True when both budgets are 0: every attack returns the observation unchanged."""
        return self.delta_m == 0 and self.delta_a == 0

    def blocks(self, dims: Sequence[int]) -> list[Block]:
        if len(dims) != len(self.keys):
            raise ValueError(f"got {len(dims)} feature sizes for keys {self.keys}")
        out, start = [], 0
        for key, d in zip(self.keys, dims):
            out.append(Block(key, "m", start, start + d, self.delta_m))
            out.append(Block(key, "a", start + d, start + 2 * d, self.delta_a))
            start += 2 * d
        return out

    def size(self, dims: Sequence[int]) -> int:
        return 2 * int(sum(dims))

    def radius_vector(self, dims: Sequence[int], device=None, dtype=torch.float32) -> torch.Tensor:
        """Per-coordinate radius of the block each coordinate belongs to, shape ``(size,)``."""
        return torch.cat([torch.full((b.stop - b.start,), b.radius, dtype=dtype, device=device)
                          for b in self.blocks(dims)])

    def block_sum(self, x: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
        """Sum of ``x`` over each block: ``(N, size) -> (N, n_blocks)``."""
        sizes = self._sizes(dims)
        if len(set(sizes)) == 1:  # one key: equal blocks, one reduction over a view
            return x.unflatten(-1, (len(sizes), sizes[0])).sum(-1)
        return torch.stack([x[..., b.start:b.stop].sum(-1) for b in self.blocks(dims)], -1)

    def block_expand(self, v: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
        """Repeat a per-block value over its coordinates: ``(N, n_blocks) -> (N, size)``."""
        sizes = self._sizes(dims)
        if len(set(sizes)) == 1:
            return v.unsqueeze(-1).expand(*v.shape, sizes[0]).flatten(-2)
        return torch.repeat_interleave(v, torch.tensor(sizes, device=v.device), dim=-1)

    def _sizes(self, dims: Sequence[int]) -> list[int]:
        if len(dims) != len(self.keys):
            raise ValueError(f"got {len(dims)} feature sizes for keys {self.keys}")
        return [int(d) for d in dims for _ in range(2)]  # [m_k1, a_k1, m_k2, a_k2, ...]

    # ------------------------------------------------------------------ geometry
    def norms(self, delta: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
        """L1 norm of every block, ``(N, n_blocks)``, in block order ``[m_k1, a_k1, ...]``."""
        return self.block_sum(delta.abs(), dims)

    def radii(self, dims: Sequence[int], device=None, dtype=torch.float32) -> torch.Tensor:
        return torch.tensor([b.radius for b in self.blocks(dims)], device=device, dtype=dtype)

    def is_feasible(self, delta: torch.Tensor, dims: Sequence[int], rtol: float = 1e-5,
                    atol: float = 1e-7) -> torch.Tensor:
        """Per-sample bool: every block inside its ball (up to float rounding)."""
        r = self.radii(dims, delta.device, delta.dtype)
        return (self.norms(delta, dims) <= r * (1 + rtol) + atol).all(-1)

    def project(self, delta: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
        """Exact Euclidean projection of every block onto its L1 ball."""
        return torch.cat([project_l1_ball(delta[..., b.start:b.stop], b.radius)
                          for b in self.blocks(dims)], -1)

    def vertex_oracle(self, grad: torch.Tensor, dims: Sequence[int]) -> torch.Tensor:
        """``argmax_{delta in the set} <grad, delta>``, per sample: a vertex of every ball.

        The linear maximiser over an L1 ball of radius ``r`` puts the whole budget on the
        coordinate of largest ``|grad|``, with that coordinate's sign (Frank-Wolfe's linear
        minimisation oracle, here maximising). ``grad`` has shape ``(N, size)``; ties go to
        the first coordinate, a zero gradient to ``+r e_1``.
        """
        out = torch.zeros_like(grad)
        for b in self.blocks(dims):
            if b.radius == 0:
                continue
            g = grad[..., b.start:b.stop]
            i = g.abs().argmax(-1, keepdim=True)
            sign = torch.where(g.gather(-1, i) < 0, -1.0, 1.0).to(grad.dtype)
            out[..., b.start:b.stop].scatter_(-1, i, sign * b.radius)
        return out

    def sample(self, n: int | Sequence[int], dims: Sequence[int], *,
               generator: torch.Generator | None = None, boundary: bool = False,
               vertices: bool = False, device=None, dtype=torch.float32) -> torch.Tensor:
        """Uniform draws inside (or on the boundary of, or among the vertices of) every
        ball, shape ``(*n, size)``."""
        shape = (n,) if isinstance(n, int) else tuple(n)
        if vertices:
            return torch.cat([sample_l1_vertices(shape, b.stop - b.start, b.radius,
                                                 generator=generator, dtype=dtype,
                                                 device=device)
                              for b in self.blocks(dims)], -1)
        return torch.cat([sample_l1_ball(shape, b.stop - b.start, b.radius, generator=generator,
                                         boundary=boundary, dtype=dtype, device=device)
                          for b in self.blocks(dims)], -1)

    def zeros(self, n: int, dims: Sequence[int], device=None, dtype=torch.float32) -> torch.Tensor:
        """The reference ``Delta_bar`` (no perturbation)."""
        return torch.zeros(n, self.size(dims), device=device, dtype=dtype)

    # ------------------------------------------------------------------ action on s
    def apply(self, obs: Mapping[NestedKey, torch.Tensor], delta: torch.Tensor,
              dims: Sequence[int]) -> dict[NestedKey, torch.Tensor]:
        """``s~_k = (1 + (Delta^m_k - 1)) * s_k + Delta^a_k`` for every key (Eq. 4)."""
        out = {}
        for bm, ba in zip(self.blocks(dims)[0::2], self.blocks(dims)[1::2]):
            s = obs[bm.key]
            out[bm.key] = (1 + delta[..., bm.start:bm.stop]) * s + delta[..., ba.start:ba.stop]
        return out

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(delta_m={self.delta_m}, delta_a={self.delta_a}, "
                f"keys={self.keys})")

