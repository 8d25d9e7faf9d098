"""Model testing (paper, Sec. IV-B-3, Fig. 4): the command line, and the public names.

The pieces live in one module each: test episodes clean and under attack
(:mod:`rgcrl_trl.rollouts`), loading a saved model (:mod:`rgcrl_trl.policy_loading`), the
``attack`` config section to an attack (:mod:`rgcrl_trl.attacks.config`) and Table II's
protocol for one model (:mod:`rgcrl_trl.protocol`); they are re-exported here.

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

``--video out.mp4`` (or ``.gif``) renders test episodes instead, clean and under ``--attack``
side by side (:mod:`rgcrl_trl.video`)::

    python -m rgcrl_trl.evaluate models/Push/rgcrl_s0.pt --video push.gif --attack mixed

The JSON holds the per-episode values, so that a sweep (:mod:`rgcrl_trl.sweep`) can pool
mean +- std over seeds x episodes as Table II's stds read.

What it does not do: it never attacks the goal, and it does not average over several test
seeds (one ``--seed`` per call; the sweep gives each training seed its own).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from rgcrl_trl.attacks.config import MIXED_KEYS, attack_from_config, scaled_budget  # noqa: F401
from rgcrl_trl.run_files import atomic_write_json
from rgcrl_trl.policy_loading import load_agent, load_policy  # noqa: F401
from rgcrl_trl.protocol import (CLEAN_NAMES, DEFAULT_SEED, attack_names,  # noqa: F401
                                attacked_at, evaluate_checkpoint, is_attack_name, parse_scales,
                                summarize)
from rgcrl_trl.rollouts import DIVERGENCE_KEY, evaluate_policy, evaluate_under_attack  # noqa: F401
from rgcrl_trl.video import add_video_args, record_video


def main(argv=None) -> dict:
    """``python -m rgcrl_trl.evaluate CHECKPOINT [--attack NAME] [--budget-scales 0,0.5,1,2]
    [--episodes 100] [--budget-episodes N] [--seed S] [--json OUT] [--video OUT.mp4]``."""
    parser = argparse.ArgumentParser(
        prog="python -m rgcrl_trl.evaluate",
        description="Table II's test protocol (Fig. 4) for a recipe checkpoint: clean success, "
                    "then success and robustness (Eq. 4) under an attack at each budget scale.")
    parser.add_argument("checkpoint", help="a run's checkpoint.pt, or the state.pt of a run in "
                                           "progress or stopped (its current networks)")
    parser.add_argument("--attack", default="none",
                        help=f"one of {attack_names()}, or learned:<adversary checkpoint> "
                             f"(recipes/adversary.py) (default none: clean only); the budget "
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
    parser.add_argument("--video", default=None,
                        help="render test episodes to this .gif or .mp4 instead of the protocol: "
                             "clean and under --attack, side by side (rgcrl_trl.video)")
    add_video_args(parser)
    args = parser.parse_args(argv)

    if not is_attack_name(args.attack):
        parser.error(f"unknown attack {args.attack!r}; valid attacks are {attack_names()} or "
                     f"learned:<adversary checkpoint that exists>")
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
    if args.video is not None:
        try:
            out = record_video(args.checkpoint, args.video, attack=args.attack,
                               attack_cfg=attack_cfg, episodes=args.video_episodes,
                               seed=args.seed, width=args.width, every=args.every)
        except (FileNotFoundError, ValueError, ImportError) as err:
            parser.exit(2, f"{parser.prog}: error: {err}\n")
        print(json.dumps(out), flush=True)
        return out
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
        # never leave a half-written file that a rerun would skip
        atomic_write_json(result, args.json, indent=1)
    return result


if __name__ == "__main__":
    main()
