"""``make_attack(name, policy, **cfg)``: build any attack of the package by name.

Names: ``random``, ``gaussian``, ``whitebox``, ``blackbox``, ``mixed``, ``pgd``, ``critic``,
``vertex``, ``strongest``.
Shared arguments (``delta_m``, ``delta_a``, ``keys``, ``out_keys``, ``action_key``) go to
every attack that takes them; the rest go to the attack's class (see each class). For
``mixed``, ``whitebox={...}`` and ``blackbox={...}`` hold the sub-attacks' own arguments;
``omega`` and ``draw`` are the mix's.

Seeding: ``seed=`` (an int) or ``generator=`` (a ``torch.Generator``) makes a run repeat
exactly; for ``mixed`` one generator drives the coin and both sub-attacks. Without either,
the generator is seeded from torch's global RNG when the attack is built.

What it does not do: it does not build the policy, critic or normaliser, and it does not
read config files (pass a dict: ``make_attack(**cfg.attack, policy=actor)``).
"""
from __future__ import annotations

from .base import Attack, make_generator
from .blackbox import BlackBoxAttack
from .critic import CriticAttack
from .mixed import MixedAttack
from .noise import GaussianAttack, RandomAttack
from .pgd import PGDAttack
from .strongest import StrongestAttack
from .vertex import VertexAttack
from .whitebox import WhiteBoxAttack

__all__ = ["make_attack", "ATTACKS"]

ATTACKS = {
    "random": RandomAttack,
    "gaussian": GaussianAttack,
    "whitebox": WhiteBoxAttack,
    "blackbox": BlackBoxAttack,
    "mixed": MixedAttack,
    "pgd": PGDAttack,
    "critic": CriticAttack,
    "vertex": VertexAttack,
    "strongest": StrongestAttack,
}


def make_attack(name: str, policy, *, seed: int | None = None, generator=None,
                critic=None, std=None, **cfg) -> Attack:
    """Build the attack ``name`` on ``policy``.

    Args:
        name: one of :data:`ATTACKS`.
        policy: the TensorDict policy ``pi(s||g)`` attacked.
        seed, generator: randomness (see the module docstring).
        critic: required by ``critic``.
        std: required by ``pgd`` (normaliser, ``RunningNorm``, tensor or dict of them).
        **cfg: the attack's arguments (``delta_m``, ``delta_a``, ``steps``, ``iterations``, ...).

    Raises:
        ValueError: for an unknown name (listing the valid ones) or a missing requirement.
    """
    if name not in ATTACKS:
        raise ValueError(f"unknown attack {name!r}; valid attacks are {sorted(ATTACKS)}")
    gen = make_generator(seed, generator)
    if name == "mixed":
        shared = {k: cfg.pop(k) for k in ("delta_m", "delta_a", "keys", "action_key")
                  if k in cfg}
        wb_cfg = {**shared, **cfg.pop("whitebox", {})}
        bb_cfg = {**shared, **cfg.pop("blackbox", {})}
        whitebox = WhiteBoxAttack(policy, generator=gen, **wb_cfg)
        blackbox = BlackBoxAttack(policy, generator=gen, **bb_cfg)
        return MixedAttack(whitebox, blackbox, generator=gen, **cfg)
    if name == "critic":
        if critic is None:
            raise ValueError("attack 'critic' needs critic=<TensorDict critic Q(s, a, g)>")
        return CriticAttack(policy, critic, generator=gen, **cfg)
    if name == "pgd":
        if std is None:
            raise ValueError("attack 'pgd' needs std=<InputNormalizer | RunningNorm | tensor>")
        return PGDAttack(policy, std, generator=gen, **cfg)
    return ATTACKS[name](policy, generator=gen, **cfg)
