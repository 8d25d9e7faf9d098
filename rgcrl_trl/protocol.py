"""Table II's test protocol for one saved model (paper, Sec. IV-B-3): clean, then under an
attack of the zoo at several multiples of the budget.

:func:`evaluate_checkpoint` returns a JSON-able dict holding the per-episode values, so that
a sweep (:mod:`rgcrl_trl.sweep`) can pool mean +- std over seeds x episodes as Table II's
stds read; :func:`summarize` drops those lists. ``python -m rgcrl_trl.evaluate`` is its
command line.

What it does not do: it does not average over several test seeds (one ``seed`` per call; the
sweep gives each training seed its own).
"""
from __future__ import annotations

import time
from pathlib import Path

import torch

from rgcrl_trl.attacks import ATTACKS
from rgcrl_trl.attacks.config import LEARNED_PREFIX, attack_from_config, scaled_budget
from rgcrl_trl.policy_loading import load_agent, load_policy
from rgcrl_trl.envs import make_env
from rgcrl_trl.rollouts import evaluate_policy, evaluate_under_attack

__all__ = ["CLEAN_NAMES", "DEFAULT_SEED", "attack_names", "evaluate_checkpoint", "is_attack_name",
           "parse_scales", "summarize"]

#: ``--attack`` values: no attack (clean only) or any attack of the zoo.
CLEAN_NAMES = ("none", "clean")
DEFAULT_SEED = 123_456


def attack_names() -> list[str]:
    """Valid ``--attack`` values: ``none``/``clean`` and the zoo's names (and
    ``learned:<path>``, see :func:`is_attack_name`)."""
    return [*CLEAN_NAMES, *sorted(ATTACKS)]


def is_attack_name(name: str) -> bool:
    """A valid ``--attack``: one of :func:`attack_names`, or ``learned:<path>`` naming an
    existing adversary checkpoint (``recipes/adversary.py``)."""
    if str(name).startswith(LEARNED_PREFIX):
        return Path(name[len(LEARNED_PREFIX):]).is_file()
    return name in attack_names()


def _pooled(values) -> tuple[float, float]:
    t = torch.tensor([float(v) for v in values], dtype=torch.float64)
    return float(t.mean()), float(t.std(unbiased=False))


def evaluate_checkpoint(checkpoint, *, attack: str = "mixed", budget_scales=(1.0,),
                        episodes: int = 100, budget_episodes: int | None = None,
                        seed: int = DEFAULT_SEED, attack_cfg=None, eps: float = 0.1,
                        log=None) -> dict:
    """Table II's protocol for one recipe checkpoint: clean, then under ``attack`` per scale.

    The clean run and every attacked run replay the same ``episodes`` test episodes (a fresh
    env seeded with ``seed`` each time; the attack has its own generator, seeded
    ``seed + 1``), so scale 0 reproduces the clean episodes exactly (``f = 0``). The
    nominal budget (scale 1) is tested on ``episodes`` episodes, the other scales on
    ``budget_episodes`` (default ``episodes``). ``attack_cfg`` (a mapping like a recipe's
    ``attack`` section) replaces the checkpoint's own section; by default the budget is the
    one the model was trained and evaluated with.

    Returns a JSON-able dict: ``clean`` and one ``attacked`` entry per scale, each with its
    mean, std over episodes (``ddof=0``, as Table II) and the per-episode lists.
    """
    names = attack_names()
    if not is_attack_name(attack):
        raise ValueError(f"unknown attack {attack!r}; valid attacks are {names} or "
                         f"{LEARNED_PREFIX}<adversary checkpoint that exists>")
    for label, n in (("episodes", episodes), ("budget_episodes", budget_episodes)):
        if n is not None and not (isinstance(n, int) and not isinstance(n, bool) and n > 0):
            raise ValueError(f"{label} must be a positive int, got {n!r}")
    scales = [float(x) for x in budget_scales]
    bad = [x for x in scales if not (0 <= x < float("inf"))]
    if bad:
        raise ValueError(f"budget scales must be finite numbers >= 0, got {bad}")
    budget_episodes = budget_episodes or episodes
    log = log or (lambda msg: None)

    t_start = time.perf_counter()
    critic = None
    if attack == "critic":
        try:
            actor, critic, normalizer, cfg = load_agent(checkpoint)
        except (RuntimeError, KeyError) as err:  # e.g. a loss without twin critics
            first = str(err).strip().splitlines()[0]
            raise ValueError(f"attack 'critic' cannot rebuild the critic of {str(checkpoint)!r}:"
                             f" {first}") from None
    else:
        actor, normalizer, cfg = load_policy(checkpoint)
    task, steps = cfg["env"]["task"], cfg["env"]["episode_steps"]

    def env():
        return make_env(task, seed=seed, max_episode_steps=steps)

    result = {"checkpoint": str(checkpoint), "task": task, "attack": attack, "seed": seed,
              "episodes": episodes, "budget_episodes": budget_episodes,
              "episode_steps": steps}
    t0 = time.perf_counter()
    clean_env = env()
    clean = evaluate_policy(clean_env, actor, episodes, steps, per_episode=True)
    clean_env.close()
    clean["success_std"] = _pooled(clean["successes"])[1]
    clean["time_s"] = time.perf_counter() - t0
    result["clean"] = clean
    log(f"clean: success {clean['success_rate']:.3f} ({episodes} episodes, "
        f"{clean['time_s']:.0f} s)")
    result["attacked"] = []
    if attack in CLEAN_NAMES:
        result["time_s"] = time.perf_counter() - t_start
        return result

    if attack_cfg is None:
        if "attack" not in cfg:
            raise ValueError(f"checkpoint {str(checkpoint)!r} has no 'attack' config section; "
                             f"pass the budget explicitly (--attack-config recipes/<method>.yaml)")
        attack_cfg, source = cfg["attack"], "checkpoint"
    else:
        source = "given"
    attack_cfg = dict(attack_cfg)
    result.update(attack_config=attack_cfg, attack_source=source)
    if attack == "pgd":
        result["eps"] = eps
    for scale in scales:
        n = episodes if scale == 1.0 else budget_episodes
        t0 = time.perf_counter()
        adversary = attack_from_config(attack, actor, attack_cfg, scale=scale, seed=seed + 1,
                                       critic=critic, normalizer=normalizer, eps=eps)
        attacked_env = env()
        row = evaluate_under_attack(attacked_env, actor, adversary, n, steps, per_episode=True)
        attacked_env.close()
        budget = scaled_budget(attack_cfg, scale)
        size = ({"eps": eps * scale} if attack == "pgd" else
                {"delta_m": budget["delta_m"], "delta_a": budget["delta_a"]})
        entry = {"scale": scale, "episodes": n, **size, **row,
                 "time_s": time.perf_counter() - t0}
        result["attacked"].append(entry)
        log(f"{attack} x{scale:g}: success {row['success_rate']:.3f}, robustness "
            f"{row['robustness']:.4f} +- {row['robustness_std']:.4f} ({n} episodes, "
            f"{entry['time_s']:.0f} s)")
    result["time_s"] = time.perf_counter() - t_start
    return result


def attacked_at(result: dict, scale: float = 1.0) -> dict | None:
    """The row of ``result["attacked"]`` at ``scale`` times the budget (1: Table II's), or None."""
    return next((r for r in result.get("attacked", []) if r.get("scale") == scale), None)


def summarize(result: dict) -> dict:
    """``result`` of :func:`evaluate_checkpoint` without its per-episode lists."""
    lists = ("successes", "robustness_per_episode")
    out = {k: v for k, v in result.items() if k not in ("clean", "attacked")}
    out["clean"] = {k: v for k, v in result["clean"].items() if k not in lists}
    out["attacked"] = [{k: v for k, v in row.items() if k not in lists}
                       for row in result["attacked"]]
    return out


def parse_scales(text: str) -> list[float]:
    """``"0,0.5,1,2"`` -> ``[0.0, 0.5, 1.0, 2.0]``; raises ValueError naming a bad entry."""
    scales = []
    for item in str(text).split(","):
        try:
            x = float(item)
        except ValueError:
            raise ValueError(f"budget scale {item.strip()!r} is not a number") from None
        if not (0 <= x < float("inf")):
            raise ValueError(f"budget scale {item.strip()!r} must be a finite number >= 0")
        if x in scales:
            raise ValueError(f"budget scale {x:g} is given twice")
        scales.append(x)
    return scales


