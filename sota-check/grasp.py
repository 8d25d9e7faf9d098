"""Which PickAndPlace goals a policy solves (why a method may sit far below the paper):
success split by the goal's height above the table, and whether the object was lifted.

    python sota-check/grasp.py --task PickAndPlace [--methods rgcrl] [--seeds 0]
        [--episodes 100] [--json docs/saturation/PickAndPlace_grasp.json]
    python sota-check/grasp.py --paths REV:docs/curves/state/<commit>/rgcrl_PickAndPlace_s0.pt

panda-gym's PickAndPlace puts 30 % of its goals on the table and the others uniformly up to
0.2 m above it (``PickAndPlace._sample_goal``); success is a distance below 0.05 m. A policy
that pushes the cube and never lifts it therefore solves the table goals and the lowest air
goals only, and its success stops near 0.3-0.45 however long it trains. This script tells that
policy from one that grasps: per policy, ``--episodes`` clean test episodes of the Table II test
env (seed ``123456 + seed``, deterministic actions, as in
:func:`rgcrl_trl.rollouts.evaluate_policy`), and for each the goal's height above the object's
start (``desired_goal`` z less ``achieved_goal`` z at the reset), the highest the object rose
during the episode, and success at the last step. Policies are named as in
``sota-check/saturation.py`` (released files, any checkpoint or state, or ``REV:PATH``).

What it does not do: it does not attack, and it is not part of Table II.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "sota-check"))
from saturation import add_policy_arguments, policy_rows  # noqa: E402  (which policies; --json)

from rgcrl_trl.envs import make_env  # noqa: E402
from rgcrl_trl.policy_loading import load_policy_weights  # noqa: E402
from rgcrl_trl.evaluate import load_policy  # noqa: E402
from rgcrl_trl.sweep import DEFAULT_EVAL_SEED  # noqa: E402  (test env of seed s: + s)

#: goal heights above the object's start (m): on the table (panda-gym's 30 %), within the
#: success distance of the table (reachable by pushing), and above it (only by lifting)
SUCCESS_DISTANCE = 0.05
BINS = (("table", 0.0, 0.005), ("low air", 0.005, SUCCESS_DISTANCE),
        ("high air", SUCCESS_DISTANCE, float("inf")))
#: the object counts as lifted once it rose this far above its start (m; the cube is 0.04)
LIFTED = 0.01


def goal_bins(goal_heights: torch.Tensor) -> list[tuple[str, torch.Tensor]]:
    """``(name, mask)`` per bin of :data:`BINS`: which episodes' goals lie at that height."""
    return [(name, (goal_heights >= lo) & (goal_heights < hi)) for name, lo, hi in BINS]


def split(goal_heights, max_lifts, successes) -> dict:
    """Per-episode lists -> success per goal-height bin, the share of episodes with the object
    lifted, and the success of the high-air goals among lifted and unlifted episodes."""
    h, lift, ok = (torch.as_tensor(x, dtype=torch.float64)
                   for x in (goal_heights, max_lifts, successes))
    if not (h.shape == lift.shape == ok.shape and h.ndim == 1 and h.numel() > 0):
        raise ValueError(f"split needs three equal non-empty per-episode lists, got lengths "
                         f"{len(goal_heights)}, {len(max_lifts)}, {len(successes)}")
    bins = {}
    for name, mask in goal_bins(h):
        n = int(mask.sum())
        bins[name] = {"episodes": n, "success": float(ok[mask].mean()) if n else None}
    lifted = lift > LIFTED
    return {"episodes": h.numel(), "success": float(ok.mean()), "bins": bins,
            "lifted_share": float(lifted.float().mean()),
            "mean_max_lift": float(lift.mean())}


@torch.no_grad()
def grasp(path: Path, episodes: int = 100) -> dict:
    """Roll out ``episodes`` clean test episodes of the policy in ``path``; :func:`split` of them."""
    actor, _, cfg = load_policy(path)
    task, steps, seed = cfg["env"]["task"], cfg["env"]["episode_steps"], cfg["env"]["seed"]
    if "PickAndPlace" not in str(task):
        raise ValueError(f"{path} is a policy for {task!r}: the goal heights of this check are "
                         "PickAndPlace's")
    env = make_env(task, seed=DEFAULT_EVAL_SEED + seed, max_episode_steps=steps)
    heights, lifts, successes = [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(steps, actor, break_when_any_done=True)
            z0 = td["achieved_goal"][0, 2]
            heights.append(float(td["desired_goal"][0, 2] - z0))
            lifts.append(float(td["next", "achieved_goal"][:, 2].max() - z0))
            successes.append(float(td["next", "is_success"][-1].item()))
    env.close()
    return {"task": task, "seed": seed, "env_steps": load_policy_weights(path).get("env_steps"),
            **split(heights, lifts, successes)}


def table(rows: list[dict]) -> str:
    names = [name for name, _, _ in BINS]
    head = " | ".join(f"{n} goals: success (episodes)" for n in names)
    lines = [f"| policy | env steps | success | {head} | object lifted > {LIFTED} m | mean max lift (m) |",
             "| --- | --- | --- | " + " | ".join("---" for _ in names) + " | --- | --- |"]
    for r in rows:
        cells = " | ".join("-" if r["bins"][n]["success"] is None
                           else f"{r['bins'][n]['success']:.2f} ({r['bins'][n]['episodes']})"
                           for n in names)
        lines.append(f"| {r['path']} | {r['env_steps'] or '-'} | {r['success']:.2f} | {cells} | "
                     f"{r['lifted_share']:.2f} | {r['mean_max_lift']:.3f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_policy_arguments(p)
    p.add_argument("--episodes", type=int, default=100)
    args = p.parse_args(argv)
    if args.episodes <= 0:
        p.error(f"--episodes must be > 0, got {args.episodes}")
    print(table(policy_rows(p, args, lambda path: grasp(path, args.episodes))), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
