"""PGD under an L-infinity bound on *normalised* observations (SA-DDPG / ATLA protocol).

Not part of the paper: the standard yardstick of the robust-RL literature (Zhang et al.
2020, "Robust deep RL against adversarial perturbations on state observations", SA-DDPG;
Zhang et al. 2021, ATLA), kept so our agents can be read on that scale too. The budget is

    | s~_i - s_i | <= eps * std_i        for every feature i,

``std`` being the observation normaliser's standard deviation (eps in std units). The
objective is the paper's ``f`` (Eq. 4), which is SA-DDPG's "MAD" attack objective with the L2
action distance. ``steps`` [10] signed-gradient ascent steps of size ``step_size``
[``2.5 * eps / steps``, Madry et al. 2018] from a uniform random start in the box [on], with
projection (clamping) onto the box after every step.

What it does not do: it does not use the paper's ``Delta^m / Delta^a`` set (``last_delta``
stays ``None``), it does not clip ``s~`` to the normaliser's +-5 clip range, and it reads the
normaliser's current statistics at every call (they move during training).
"""
from __future__ import annotations

import torch
from tensordict.utils import unravel_key

from .base import Attack

__all__ = ["PGDAttack"]


class PGDAttack(Attack):
    """L-inf PGD on normalised observations maximising ``f`` (see the module docstring).

    Args:
        policy: see :class:`~rgcrl_trl.attacks.base.Attack`.
        std: the per-feature std: an :class:`~rgcrl_trl.models.InputNormalizer` (its
            observation statistics), a :class:`~rgcrl_trl.models.RunningNorm`, a tensor, or a
            dict mapping every attacked key to one of the latter two. Read at every call.
        eps: the bound in std units (default 0.1; must be >= 0).
        steps, step_size, random_start: see the module docstring.
    """

    def __init__(self, policy, std, eps: float = 0.1, *, steps: int = 10,
                 step_size: float | None = None, random_start: bool = True, **kwargs):
        if kwargs.get("delta_key") is not None:
            raise ValueError("PGDAttack does not search the Delta set: delta_key must be None")
        super().__init__(policy, **kwargs)
        from .perturbation import check_budget
        self.eps = check_budget("eps", eps)
        if not (isinstance(steps, int) and steps >= 0):
            raise ValueError(f"steps must be an int >= 0, got {steps!r}")
        self.steps = steps
        self.step_size = (2.5 * self.eps / max(steps, 1) if step_size is None
                          else check_budget("step_size", step_size))
        self.random_start = bool(random_start)
        self.__dict__["std_source"] = std  # held, not registered
        for k in self.obs_keys:
            self.std(k)  # fail early on an unusable source

    def std(self, key) -> torch.Tensor:
        """The current std of ``key`` (1-D tensor)."""
        src = self.std_source
        if isinstance(src, dict):
            src = {unravel_key(k): v for k, v in src.items()}
            if key not in src:
                raise KeyError(f"std dict has no entry for attacked key {key!r}")
            src = src[key]
        if hasattr(src, "obs") and hasattr(src, "obs_key"):  # InputNormalizer
            if unravel_key(src.obs_key) != key:
                raise ValueError(f"the normaliser's observation key is {src.obs_key!r}, the "
                                 f"attacked key is {key!r}: pass a dict of stds")
            src = src.obs
        if hasattr(src, "std") and not isinstance(src, torch.Tensor):  # RunningNorm
            src = src.std
        if not isinstance(src, torch.Tensor):
            raise TypeError(f"cannot read a std from {type(src).__name__}")
        if not (torch.isfinite(src).all() and (src > 0).all()):
            raise ValueError("the std must be finite and > 0")
        return src.detach().reshape(-1)

    def _attack(self, flat, clean_action, dims):
        obs = self._obs(flat)
        if self.eps == 0:
            return {k: v.clone() for k, v in obs.items()}
        std = {k: self.std(k).to(obs[k]) for k in self.obs_keys}
        if self.random_start:
            z = {k: (torch.rand(v.shape, generator=self.generator, device=self.generator.device)
                     .to(v) * 2 - 1) * self.eps for k, v in obs.items()}
        else:
            z = {k: torch.zeros_like(v) for k, v in obs.items()}
        for _ in range(self.steps):
            zz = {k: v.detach().requires_grad_(True) for k, v in z.items()}
            f = self.objective(flat, {k: obs[k] + std[k] * zz[k] for k in obs}, clean_action)
            grads = torch.autograd.grad(f.sum(), list(zz.values()))
            with torch.no_grad():
                z = {k: (zz[k] + self.step_size * g.sign()).clamp(-self.eps, self.eps)
                     for k, g in zip(zz, grads)}
        return {k: obs[k] + std[k] * z[k].detach() for k in obs}

    def extra_repr(self) -> str:
        return f"eps={self.eps}, steps={self.steps}, step_size={self.step_size}"
