"""Model testing (paper, Sec. IV-B-3, Fig. 4): run test episodes, report success.

``evaluate_policy(env, policy, episodes)`` rolls out ``episodes`` whole episodes with the
deterministic policy and returns the success rate, where an episode succeeds if
``("next", "is_success")`` is true at its *last* step (Table II's success rate). To test
under attack, pass an env wrapped in ``TransformedEnv(env, ObservationAttack(...))``: the
policy then observes the perturbed state at every step (Fig. 4); ``evaluate_under_attack``
does that and also reports the robustness, Eq. 4 averaged over the steps of each episode.

``evaluate_checkpoint`` is Table II's protocol for one saved model (clean, then under any
attack of the zoo at several multiples of the budget), and the command line runs it::

    python -m rgcrl_trl.evaluate runs/td3_her_Reach_s0/checkpoint.pt --attack mixed \
        --budget-scales 0,0.5,1,2 --episodes 100 --json eval.json

A run's ``state.pt`` (a run in progress or stopped, e.g. a long Push run) works in place of
``checkpoint.pt``: its current networks are evaluated.

The JSON holds the per-episode values, so that a sweep (:mod:`rgcrl_trl.sweep`) can pool
mean +- std over seeds x episodes as Table II's stds read.

What it does not do: it never attacks the goal, and it does not average over several test
seeds (one ``--seed`` per call; the sweep gives each training seed its own).
"""
from __future__ import annotations

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type


@torch.no_grad()
def evaluate_policy(env, policy, episodes: int, max_steps: int | None = None, *,
                    per_episode: bool = False) -> dict:
    """Success rate (and mean return) of ``policy`` over ``episodes`` episodes of ``env``.

    With ``per_episode=True`` the result also holds ``successes`` (one 0/1 float per
    episode), which pooled statistics over seeds x episodes need.
    """
    if not (isinstance(episodes, int) and episodes > 0):
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    steps = max_steps or getattr(env, "max_episode_steps", None) or 50
    successes, returns = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(steps, policy, break_when_any_done=True)
            successes.append(bool(td["next", "is_success"][-1].item()))
            returns.append(float(td["next", "reward"].sum()))
    out = {
        "success_rate": sum(successes) / episodes,
        "return": sum(returns) / episodes,
        "episodes": episodes,
    }
    if per_episode:
        out["successes"] = [float(x) for x in successes]
    return out


DIVERGENCE_KEY = "policy_divergence"


@torch.no_grad()
def evaluate_under_attack(env, policy, attack, episodes: int, max_steps: int = 50, *,
                          per_episode: bool = False) -> dict:
    """Fig. 4's testing scheme: the policy observes ``s~ = attack(s)`` at every step.

    Returns the success rate (``is_success`` at the last step), the robustness (Eq. 4
    averaged over the steps of an episode, then over episodes; lower is more robust), and
    the per-episode standard deviations (Table II's ``+-``). With ``per_episode=True`` it
    also returns the lists ``successes`` and ``robustness_per_episode``.
    """
    from torchrl.envs import TransformedEnv

    from rgcrl_trl.attacks import ObservationAttack

    if not (isinstance(episodes, int) and episodes > 0):
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    attacked = TransformedEnv(env, ObservationAttack(attack, divergence_key=DIVERGENCE_KEY))
    successes, robustness = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = attacked.rollout(max_steps, policy, break_when_any_done=True)
            successes.append(float(td["next", "is_success"][-1].item()))
            robustness.append(float(td[DIVERGENCE_KEY].mean()))
    s, r = torch.tensor(successes), torch.tensor(robustness)
    out = {"success_rate": float(s.mean()), "success_std": float(s.std(unbiased=False)),
           "robustness": float(r.mean()), "robustness_std": float(r.std(unbiased=False))}
    if per_episode:
        out.update(successes=successes, robustness_per_episode=robustness)
    return out


def load_policy(path, env=None):
    """Rebuild the deterministic actor of a recipe checkpoint: ``(actor, normalizer, config)``.

    ``path`` is a finished run's ``checkpoint.pt`` or the ``state.pt`` of a run in progress or
    stopped (its current networks), read with ``weights_only=True``. ``env`` (for the specs)
    defaults to ``make_env(config["env"]["task"])``.
    """
    from rgcrl_trl.checkpointing import load_policy_weights
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic

    ckpt = load_policy_weights(path)
    cfg = ckpt["config"]
    if env is None:
        env = make_env(cfg["env"]["task"], max_episode_steps=cfg["env"]["episode_steps"])
    actor, _, normalizer = make_actor_critic(env)
    if "sac" in cfg:  # SAC-HER: a stochastic actor, evaluated in its deterministic mode
        from rgcrl_trl.models import make_sac_actor
        actor = make_sac_actor(env, normalizer)
    actor.load_state_dict(ckpt["actor"])
    if normalizer is not None:
        normalizer.load_state_dict(ckpt["normalizer"])
    return actor, normalizer, cfg


# ---------------------------------------------------------------------------- checkpoint protocol
#: ``--attack`` values: no attack (clean only) or any attack of the zoo.
CLEAN_NAMES = ("none", "clean")
DEFAULT_SEED = 123_456
#: the ``attack`` config fields that the mixed attack reads.
MIXED_KEYS = ("delta_m", "delta_a", "omega", "whitebox_steps", "eta", "xi", "step_rule",
              "step_size", "blackbox_iterations", "ucb_beta")


def attack_names() -> list[str]:
    """Valid ``--attack`` values: ``none``/``clean`` and the zoo's names."""
    from rgcrl_trl.attacks import ATTACKS

    return [*CLEAN_NAMES, *sorted(ATTACKS)]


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
                       eps: float = 0.1):
    """Attack ``name`` of the zoo at ``scale`` times the budget of an ``attack`` section.

    ``mixed`` is the recipes' Eq. 3 attack (:func:`rgcrl_trl.pipeline.make_mixed_attack`);
    ``whitebox``, ``blackbox`` and ``critic`` take that section's step / iteration settings;
    ``random`` and ``gaussian`` its budgets only. ``pgd`` has no ``Delta`` budget: ``scale``
    multiplies its L-inf bound ``eps`` (normaliser std units) and it needs ``normalizer``;
    ``critic`` needs ``critic``.
    """
    from omegaconf import OmegaConf

    from rgcrl_trl.attacks import make_attack
    from rgcrl_trl.pipeline import make_mixed_attack

    valid = attack_names()[len(CLEAN_NAMES):]
    if name not in valid:
        raise ValueError(f"unknown attack {name!r}; valid attacks are {valid}")
    if not (scale >= 0 and scale != float("inf")):
        raise ValueError(f"budget scale must be a finite number >= 0, got {scale!r}")
    cfg = scaled_budget(attack_cfg, scale)
    budget = {"delta_m": cfg["delta_m"], "delta_a": cfg["delta_a"]}
    if name == "mixed":
        missing = [k for k in MIXED_KEYS if k not in cfg]
        if missing:
            raise ValueError(f"the attack config lacks {missing} needed by the mixed attack; "
                             f"its keys are {sorted(cfg)}")
        return make_mixed_attack(OmegaConf.create(cfg), policy, seed=seed)
    if name == "pgd":
        return make_attack("pgd", policy, seed=seed, std=normalizer, eps=eps * scale)
    steps = {"steps": cfg["whitebox_steps"], "eta": cfg["eta"], "step_rule": cfg["step_rule"],
             "step_size": cfg["step_size"]} if "whitebox_steps" in cfg else {}
    if name == "whitebox":
        return make_attack("whitebox", policy, seed=seed, xi=cfg.get("xi", 0.01),
                           restarts=cfg.get("whitebox_restarts", 1), **steps, **budget)
    if name == "critic":
        return make_attack("critic", policy, seed=seed, critic=critic, **steps, **budget)
    if name == "blackbox" and "blackbox_iterations" in cfg:
        return make_attack("blackbox", policy, seed=seed, iterations=cfg["blackbox_iterations"],
                           beta=cfg["ucb_beta"],
                           n_candidates=cfg.get("blackbox_candidates", 256), **budget)
    return make_attack(name, policy, seed=seed, **budget)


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
    import time

    from rgcrl_trl.envs import make_env

    names = attack_names()
    if attack not in names:
        raise ValueError(f"unknown attack {attack!r}; valid attacks are {names}")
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
        from rgcrl_trl.attacks.measure import load_policy as load_with_critic
        from rgcrl_trl.checkpointing import load_policy_weights

        try:
            actor, critic, normalizer = load_with_critic(checkpoint)
        except (RuntimeError, KeyError) as err:  # e.g. a loss without twin critics
            first = str(err).strip().splitlines()[0]
            raise ValueError(f"attack 'critic' cannot rebuild the critic of {str(checkpoint)!r}:"
                             f" {first}") from None
        cfg = load_policy_weights(checkpoint)["config"]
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


def main(argv=None) -> dict:
    """``python -m rgcrl_trl.evaluate CHECKPOINT [--attack NAME] [--budget-scales 0,0.5,1,2]
    [--episodes 100] [--budget-episodes N] [--seed S] [--json OUT]``."""
    import argparse
    import json
    from pathlib import Path

    parser = argparse.ArgumentParser(
        prog="python -m rgcrl_trl.evaluate",
        description="Table II's test protocol (Fig. 4) for a recipe checkpoint: clean success, "
                    "then success and robustness (Eq. 4) under an attack at each budget scale.")
    parser.add_argument("checkpoint", help="a run's checkpoint.pt, or the state.pt of a run in "
                                           "progress or stopped (its current networks)")
    parser.add_argument("--attack", default="none",
                        help=f"one of {attack_names()} (default none: clean only); the budget "
                             f"is the checkpoint's own `attack` section")
    parser.add_argument("--budget-scales", default="1",
                        help="comma-separated multiples of delta_m and delta_a (default 1)")
    parser.add_argument("--episodes", type=int, default=100,
                        help="test episodes, clean and at scale 1 (paper: 100)")
    parser.add_argument("--budget-episodes", type=int, default=None,
                        help="test episodes at the other scales (default: --episodes)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the test env")
    parser.add_argument("--attack-config", default=None,
                        help="YAML file whose `attack` section replaces the checkpoint's "
                             "(e.g. recipes/config_td3_her.yaml)")
    parser.add_argument("--eps", type=float, default=0.1,
                        help="pgd only: L-inf bound in normaliser std units at scale 1")
    parser.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    parser.add_argument("--json", default=None, help="also write the full result to this file")
    args = parser.parse_args(argv)

    if args.attack not in attack_names():
        parser.error(f"unknown attack {args.attack!r}; valid attacks are {attack_names()}")
    try:
        scales = parse_scales(args.budget_scales)
    except ValueError as err:
        parser.error(str(err))
    for flag, n in (("--episodes", args.episodes), ("--budget-episodes", args.budget_episodes)):
        if n is not None and n <= 0:
            parser.error(f"{flag} must be a positive integer, got {n}")
    if args.threads <= 0:
        parser.error(f"--threads must be a positive integer, got {args.threads}")
    if not Path(args.checkpoint).is_file():
        parser.error(f"checkpoint not found: {args.checkpoint!r}")
    attack_cfg = None
    if args.attack_config is not None:
        from omegaconf import OmegaConf

        from rgcrl_trl.config import load_config
        if not Path(args.attack_config).is_file():
            parser.error(f"attack config not found: {args.attack_config!r}")
        section = load_config(args.attack_config, []).get("attack")
        if section is None:
            parser.error(f"{args.attack_config!r} has no `attack` section")
        attack_cfg = OmegaConf.to_container(section, resolve=True)

    torch.set_num_threads(args.threads)
    try:
        result = evaluate_checkpoint(
            args.checkpoint, attack=args.attack, budget_scales=scales, episodes=args.episodes,
            budget_episodes=args.budget_episodes, seed=args.seed, attack_cfg=attack_cfg,
            eps=args.eps, log=lambda msg: print(msg, flush=True))
    except (FileNotFoundError, ValueError) as err:  # unreadable checkpoint, bad attack config
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    if args.attack_config is not None and args.attack not in CLEAN_NAMES:
        result["attack_source"] = str(args.attack_config)
    print(json.dumps(summarize(result)), flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(str(args.json) + ".tmp")
        tmp.write_text(json.dumps(result, indent=1))
        tmp.replace(args.json)  # never leave a half-written file that a rerun would skip
    return result


if __name__ == "__main__":
    main()
