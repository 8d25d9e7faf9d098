"""Non-adaptive baselines in the paper's perturbation set (Eq. 4-5): uniform and Gaussian noise.

* :class:`RandomAttack`: ``Delta - Delta_bar`` uniform inside each L1 ball (or on its boundary
  with ``boundary=True``). With ``n_samples > 1`` it becomes *random search*: the best of
  ``n_samples`` uniform draws by ``f`` (Eq. 4), one policy query per draw, the baseline the
  black-box attack is compared with at an equal number of queries.
* :class:`GaussianAttack`: ``Delta^m - 1 ~ N(0, sigma_m^2 I)``, ``Delta^a ~ N(0, sigma_a^2 I)``,
  then projected exactly onto the budget. By default ``sigma_b = scale * delta_b / d`` (``d``
  the feature size), so the expected L1 norm before projection is ``~0.8 * scale * delta_b``.

What they do not do: with ``n_samples == 1`` neither queries the policy (they are not
attacks in the adversarial sense, only the noise floor against which the attacks are read).
"""
from __future__ import annotations

import torch

from .base import DeltaAttack

__all__ = ["RandomAttack", "GaussianAttack"]


class RandomAttack(DeltaAttack):
    """Uniform ``Delta`` in the budget; best-of-``n_samples`` by ``f`` when ``n_samples > 1``.

    Args:
        policy, delta_m, delta_a: see :class:`~rgcrl_trl.attacks.base.DeltaAttack`.
        n_samples: number of uniform draws per state (default 1: plain noise).
        boundary: draw on the boundary of the balls instead of inside.
        vertices: draw among the vertices of the balls (the whole budget on one coordinate
            per ball): random vertex search, the gradient-free baseline of ``docs/attacks.md``.

    Example:
        >>> attack = RandomAttack(actor, delta_m=0.05, delta_a=0.01, seed=0)  # doctest: +SKIP
        >>> td = attack(td)  # writes "observation_perturbed"                   # doctest: +SKIP
    """

    def __init__(self, policy, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 n_samples: int = 1, boundary: bool = False, vertices: bool = False,
                 **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
        if not (isinstance(n_samples, int) and n_samples >= 1):
            raise ValueError(f"n_samples must be an int >= 1, got {n_samples!r}")
        self.n_samples = n_samples
        self.boundary, self.vertices = bool(boundary), bool(vertices)
        self.needs_clean_action = n_samples > 1

    def _search(self, flat, obs, clean_action, dims):
        n = flat.shape[0]
        P = self.perturbation
        draws = P.sample((self.n_samples, n), dims, generator=self.generator,
                         boundary=self.boundary, vertices=self.vertices, device=flat.device)
        if self.n_samples == 1:
            return draws[0]
        with torch.no_grad():
            f = torch.stack([self._f(flat, obs, d, dims, clean_action) for d in draws])
        best = f.argmax(0)  # (N,)
        return draws[best, torch.arange(n, device=flat.device)]


class GaussianAttack(DeltaAttack):
    """Gaussian ``Delta - Delta_bar`` projected onto the budget (see the module docstring).

    Args:
        scale: ``sigma_b = scale * delta_b / d`` when ``sigma_m``/``sigma_a`` are not given.
        sigma_m, sigma_a: absolute standard deviations (unitless / raw units) overriding it.
    """

    def __init__(self, policy, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 scale: float = 1.0, sigma_m: float | None = None, sigma_a: float | None = None,
                 **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
        for name, v in (("scale", scale), ("sigma_m", sigma_m), ("sigma_a", sigma_a)):
            if v is not None and not (float(v) >= 0 and torch.isfinite(torch.tensor(float(v)))):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        self.scale, self.sigma_m, self.sigma_a = float(scale), sigma_m, sigma_a
        self.needs_clean_action = False

    def _search(self, flat, obs, clean_action, dims):
        P = self.perturbation
        sig = []
        for b in P.blocks(dims):
            given = self.sigma_m if b.kind == "m" else self.sigma_a
            d = b.stop - b.start
            sig.append(torch.full((d,), float(given) if given is not None
                                  else self.scale * b.radius / d))
        sigma = torch.cat(sig).to(flat.device)
        noise = torch.randn(flat.shape[0], sigma.numel(), generator=self.generator,
                            device=self.generator.device).to(flat.device)
        return P.project(noise * sigma, dims)
