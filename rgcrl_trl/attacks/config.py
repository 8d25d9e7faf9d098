"""One translator from a recipe's ``attack`` config section to an attack of the zoo.

Every user of an ``attack`` section (the RGCRL recipe's loss-side attack, every recipe's
attacked evaluation, RDDPG-HER's adversarial batches, the Table II protocol and the sweep)
builds its attack with :func:`attack_from_config`; :func:`make_mixed_attack` is its ``mixed``
case, the Eq. 3 attack. Sections saved before a field existed build with the default that
the code of that time used (:data:`SAVED_DEFAULTS`, filled in by :func:`complete_section`).
"""
from __future__ import annotations

from collections.abc import Mapping

from .factory import ATTACKS, make_attack

__all__ = ["LEARNED_PREFIX", "MIXED_KEYS", "SAVED_DEFAULTS", "attack_from_config",
           "complete_section", "make_mixed_attack", "scaled_budget"]

#: ``learned:<path>``: the adversary trained by ``recipes/adversary.py`` (its checkpoint)
LEARNED_PREFIX = "learned:"
#: the ``attack`` config fields that the mixed attack reads.
MIXED_KEYS = ("delta_m", "delta_a", "omega", "whitebox_steps", "eta", "xi", "step_rule",
              "step_size", "blackbox_iterations", "ucb_beta")
#: fields added after sections were first saved, and the value the code used before each
#: existed (the black-box's class default was 256 candidates; one white-box start; no
#: linearised vertex checked; the closed-form GP surrogate)
SAVED_DEFAULTS = {"whitebox_restarts": 1, "whitebox_candidates": 1, "blackbox_candidates": 256,
                  "blackbox_surrogate": "closed_form"}


def complete_section(cfg_attack: Mapping) -> dict:
    """The section with every :data:`SAVED_DEFAULTS` field it lacks, as it builds: two
    sections that build the same attack compare equal, however old."""
    return {**SAVED_DEFAULTS, **dict(cfg_attack)}


def make_mixed_attack(cfg_attack: Mapping, policy, *, seed: int | None = None, out_key=None):
    """The mixed attack of Eq. 3 from an ``attack`` config section."""
    missing = [k for k in MIXED_KEYS if k not in cfg_attack]
    if missing:
        raise ValueError(f"the attack config lacks {missing} needed by the mixed attack; "
                         f"its keys are {sorted(cfg_attack)}")
    kwargs = {} if out_key is None else {"out_keys": [out_key]}
    cfg_attack = complete_section(cfg_attack)
    return make_attack(
        "mixed", policy, seed=seed, delta_m=cfg_attack["delta_m"], delta_a=cfg_attack["delta_a"],
        omega=cfg_attack["omega"],
        whitebox={"steps": cfg_attack["whitebox_steps"], "eta": cfg_attack["eta"],
                  "xi": cfg_attack["xi"], "step_rule": cfg_attack["step_rule"],
                  "step_size": cfg_attack["step_size"],
                  "restarts": cfg_attack["whitebox_restarts"],
                  "candidates": cfg_attack["whitebox_candidates"]},
        blackbox={"iterations": cfg_attack["blackbox_iterations"], "beta": cfg_attack["ucb_beta"],
                  "n_candidates": cfg_attack["blackbox_candidates"],
                  "surrogate": cfg_attack["blackbox_surrogate"]},
        **kwargs)


def scaled_budget(attack_cfg, scale: float) -> dict:
    """The ``attack`` section with ``delta_m`` and ``delta_a`` multiplied by ``scale``."""
    cfg = dict(attack_cfg)
    for key in ("delta_m", "delta_a"):
        if key not in cfg:
            raise ValueError(f"the attack config has no {key!r}; its keys are {sorted(cfg)}")
        cfg[key] = float(cfg[key]) * scale
    return cfg


def attack_from_config(name: str, policy, attack_cfg, *, scale: float = 1.0,
                       seed: int | None = None, critic=None, normalizer=None,
                       eps: float = 0.1, out_key=None):
    """Attack ``name`` of the zoo at ``scale`` times the budget of an ``attack`` section.

    ``mixed`` is the recipes' Eq. 3 attack (:func:`make_mixed_attack`);
    ``whitebox``, ``blackbox`` and ``critic`` take that section's step / iteration settings;
    ``random`` and ``gaussian`` its budgets only. ``pgd`` has no ``Delta`` budget: ``scale``
    multiplies its L-inf bound ``eps`` (normaliser std units) and it needs ``normalizer``;
    ``critic`` needs ``critic``. ``out_key``: where the perturbed observation is written
    (default: over ``observation``).
    """
    valid = sorted(ATTACKS)
    if not (str(name).startswith(LEARNED_PREFIX) or name in valid):
        raise ValueError(f"unknown attack {name!r}; valid attacks are {valid} or "
                         f"{LEARNED_PREFIX}<adversary checkpoint>")
    if not (scale >= 0 and scale != float("inf")):
        raise ValueError(f"budget scale must be a finite number >= 0, got {scale!r}")
    if str(name).startswith(LEARNED_PREFIX):        # recipes/adversary.py's policy
        from .learned import LearnedAttack, adversary_map, load_adversary

        budget = scaled_budget(attack_cfg, scale)
        adversary, adv_cfg = load_adversary(name[len(LEARNED_PREFIX):])
        return LearnedAttack(policy, adversary, budget["delta_m"], budget["delta_a"], seed=seed,
                             **adversary_map(adv_cfg),
                             **({} if out_key is None else {"out_keys": [out_key]}))
    cfg = complete_section(scaled_budget(attack_cfg, scale))
    budget = {"delta_m": cfg["delta_m"], "delta_a": cfg["delta_a"]}
    out = {} if out_key is None else {"out_keys": [out_key]}
    if name == "mixed":
        return make_mixed_attack(cfg, policy, seed=seed, out_key=out_key)
    if name == "pgd":
        return make_attack("pgd", policy, seed=seed, std=normalizer, eps=eps * scale, **out)
    steps = {"steps": cfg["whitebox_steps"], "eta": cfg["eta"], "step_rule": cfg["step_rule"],
             "step_size": cfg["step_size"]} if "whitebox_steps" in cfg else {}
    if name == "whitebox":
        return make_attack("whitebox", policy, seed=seed, xi=cfg.get("xi", 0.01),
                           restarts=cfg["whitebox_restarts"],
                           candidates=cfg["whitebox_candidates"], **steps, **budget, **out)
    if name == "critic":
        return make_attack("critic", policy, seed=seed, critic=critic, **steps, **budget, **out)
    if name == "blackbox" and "blackbox_iterations" in cfg:
        return make_attack("blackbox", policy, seed=seed, iterations=cfg["blackbox_iterations"],
                           beta=cfg["ucb_beta"],
                           n_candidates=cfg["blackbox_candidates"],
                           surrogate=cfg["blackbox_surrogate"], **budget, **out)
    return make_attack(name, policy, seed=seed, **budget, **out)


