"""Mixed adversarial attack (paper, Sec. III-A, Eq. 3; Algorithm 2, line 13).

``Delta* <- black-box attack with probability omega, white-box attack with probability
1 - omega`` (``omega = 0.1``, Table I).

Where the coin is drawn (the paper does not say; ``docs/reproduction.md``):

* ``draw="call"`` [default]: one draw per call. Called on a sampled training batch, the whole
  batch gets the same kind (per training batch, as in Algorithm 2 where line 13 runs once per
  learning step); inside :class:`~rgcrl_trl.attacks.transform.ObservationAttack` every env
  step is one call, so the kind is drawn per step at test time.
* ``draw="sample"``: one draw per sample (each state of the batch, or each env of a batched
  env, gets its own kind); both attacks run on their share of the batch.

After a call, ``last_kind`` is ``"blackbox"``, ``"whitebox"`` or (``draw="sample"`` with both
present) ``"both"``, and ``last_blackbox`` is the per-sample bool mask (leading shape). With
``kind_key`` set, :meth:`forward` also writes that mask (shape ``leading + (1,)``).

What it does not do: it does not share queries or state between the two attacks, and the
two must perturb the same keys of the same policy.
"""
from __future__ import annotations

import torch
from tensordict.utils import unravel_key

from .base import Attack, DeltaAttack

__all__ = ["MixedAttack"]

DRAWS = ("call", "sample")


class MixedAttack(Attack):
    """Eq. 3: ``blackbox`` with probability ``omega``, ``whitebox`` otherwise.

    Args:
        whitebox, blackbox: two :class:`~rgcrl_trl.attacks.base.DeltaAttack` on the same
            policy and keys (usually :class:`WhiteBoxAttack` and :class:`BlackBoxAttack`).
        omega: probability of the black-box attack (default 0.1, Table I).
        draw: ``"call"`` (default) or ``"sample"`` (see the module docstring).
        out_keys, delta_key, seed, generator: see :class:`~rgcrl_trl.attacks.base.Attack`;
            ``seed`` / ``generator`` drive the coin only (the sub-attacks keep their own;
            :func:`~rgcrl_trl.attacks.make_attack` gives all three one generator).
        kind_key: optional key where :meth:`forward` writes the black-box mask.
    """

    def __init__(self, whitebox: DeltaAttack, blackbox: DeltaAttack, omega: float = 0.1, *,
                 draw: str = "call", out_keys=None, delta_key=None, kind_key=None, seed=None,
                 generator=None):
        if not 0 <= float(omega) <= 1:
            raise ValueError(f"omega must be a probability in [0, 1], got {omega!r}")
        if draw not in DRAWS:
            raise ValueError(f"draw must be one of {DRAWS}, got {draw!r}")
        if whitebox.policy is not blackbox.policy:
            raise ValueError("whitebox and blackbox must attack the same policy object")
        if whitebox.obs_keys != blackbox.obs_keys:
            raise ValueError(f"whitebox and blackbox perturb different keys: "
                             f"{whitebox.obs_keys} vs {blackbox.obs_keys}")
        super().__init__(whitebox.policy, keys=whitebox.obs_keys, out_keys=out_keys,
                         delta_key=delta_key, action_key=whitebox.action_key, seed=seed,
                         generator=generator,
                         exploration_type=whitebox.objective.exploration_type)
        self.whitebox, self.blackbox = whitebox, blackbox  # parameter-free submodules
        self.omega, self.draw = float(omega), draw
        self.kind_key = None if kind_key is None else unravel_key(kind_key)
        if self.kind_key is not None:
            self.out_keys = [*self.out_keys, self.kind_key]
        self.last_kind: str | None = None
        self.last_blackbox: torch.Tensor | None = None

    #: pi(s||g) is computed by the sub-attack drawn, if it needs it
    needs_clean_action = False

    def _attack(self, flat, clean_action, dims):
        n, dev = flat.shape[0], flat.device
        if self.draw == "call":
            coin = torch.rand((), generator=self.generator, device=self.generator.device)
            mask = (coin < self.omega).expand(n).to(dev)
        else:
            mask = (torch.rand(n, generator=self.generator,
                               device=self.generator.device) < self.omega).to(dev)
        self.last_blackbox = mask
        if self.draw == "call" and n:   # one kind for the whole batch: no gather / scatter
            b = bool(mask[0])
            attack = self.blackbox if b else self.whitebox
            self.last_kind = "blackbox" if b else "whitebox"
            out = attack._attack(flat, clean_action, dims)
            self.last_delta = attack.last_delta
            return out
        out = {k: torch.empty_like(flat.get(k)) for k in self.obs_keys}
        delta = None
        for attack, m in ((self.blackbox, mask), (self.whitebox, ~mask)):
            if not bool(m.any()):
                continue
            idx = m.nonzero().squeeze(-1)
            res = attack._attack(flat[idx], None if clean_action is None else clean_action[idx],
                                 dims)
            for k in self.obs_keys:
                out[k][idx] = res[k]
            if delta is None:
                delta = torch.zeros(n, attack.last_delta.shape[-1], device=dev)
            delta[idx] = attack.last_delta
        self.last_delta = delta
        b = bool(mask.any())
        self.last_kind = "both" if b and not bool(mask.all()) else "blackbox" if b else "whitebox"
        return out

    def perturb(self, tensordict):
        out = super().perturb(tensordict)
        lead = tensordict.get(self.obs_keys[0]).shape[:-1]
        self.last_blackbox = self.last_blackbox.reshape(lead)
        return out

    def forward(self, tensordict):
        tensordict = super().forward(tensordict)
        if self.kind_key is not None:
            tensordict.set(self.kind_key, self.last_blackbox.unsqueeze(-1))
        return tensordict

    def extra_repr(self) -> str:
        return f"omega={self.omega}, draw={self.draw!r}"
