"""Where a PickAndPlace policy's robustness f comes from: success and f of its Table II test,
split by the goal's height above the table.

    python sota-check/f_by_goal.py [--records docs/table2/tuned/runs] [--attack mixed]
        [--json docs/table2/tuned/f_by_goal_mixed.json]

Eq. 4's f is averaged over the steps of an episode, then over episodes, so a policy's f mixes
episodes of different kinds. On PickAndPlace a policy that never lifts the cube fails the
high-air goals, and what it does there (hold still, hover) may move little under attack, which
lowers its mean f without making it more robust where it succeeds. This script reads each
record's per-episode lists at the budget (``eval_<attack>.json``, scale 1) and splits them with
the goal heights of ``sota-check/grasp.py`` (table, low air, high air). Runs that share a seed
play the same test episodes, so their rows compare episode for episode.

The goal heights are not stored in the records; they are recomputed from the test env alone.
The Table II test (:func:`rgcrl_trl.protocol.evaluate_checkpoint`) plays each of its runs in a
fresh env seeded with the record's ``seed``, and panda-gym draws an episode's goal and the
cube's start at reset from the env's generator, which its steps do not touch. So the n-th reset
of a fresh env has the n-th test episode's goal, and no policy needs to be rolled out
(``tests/test_docs_scripts.py`` checks this against rollouts).

What it does not do: it does not attack or roll out policies, and it reads only scale 1.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "sota-check"))
from grasp import BINS, goal_bins  # noqa: E402  (table / low air / high air goal heights)

from rgcrl_trl.envs import make_env  # noqa: E402
from rgcrl_trl.evaluate import attacked_at  # noqa: E402

TASK = "PickAndPlace"


def goal_heights(task: str, seed: int, episodes: int) -> list[float]:
    """The goal's height above the cube's start in each of the first ``episodes`` resets of a
    fresh ``make_env(task, seed=seed)``: the Table II test episodes of that seed, in order."""
    env = make_env(task, seed=seed)
    try:
        heights = []
        for _ in range(episodes):
            td = env.reset()
            heights.append(float(td["desired_goal"][2] - td["achieved_goal"][2]))
    finally:
        env.close()
    return heights


def split_by_goal(heights, successes, f) -> dict:
    """Per-episode lists -> ``{bin: {"episodes", "success", "f"}}`` for each goal-height bin
    of ``grasp.BINS`` and ``"all"``; a bin without episodes has ``None`` figures."""
    h, ok, r = (torch.as_tensor(x, dtype=torch.float64) for x in (heights, successes, f))
    if not (h.shape == ok.shape == r.shape and h.ndim == 1 and h.numel() > 0):
        raise ValueError(f"split_by_goal needs three equal non-empty per-episode lists, got "
                         f"lengths {len(heights)}, {len(successes)}, {len(f)}")
    masks = goal_bins(h)
    masks.append(("all", torch.ones_like(h, dtype=torch.bool)))
    out = {}
    for name, mask in masks:
        n = int(mask.sum())
        out[name] = {"episodes": n,
                     "success": float(ok[mask].mean()) if n else None,
                     "f": float(r[mask].mean()) if n else None}
    return out


def record_row(path: Path) -> dict:
    """One record's split, with its run name, attack and test seed."""
    result = json.loads(path.read_text())
    if TASK not in str(result.get("task", "")):
        raise SystemExit(f"{path}: a record of task {result.get('task')!r}; the goal heights "
                         f"of this script are {TASK}'s")
    row = attacked_at(result, 1.0)
    if row is None or "robustness_per_episode" not in row:
        raise SystemExit(f"{path}: no per-episode attacked test at the budget (scale 1)")
    successes, f = row["successes"], row["robustness_per_episode"]
    heights = goal_heights(result["task"], int(result["seed"]), len(successes))
    try:
        bins = split_by_goal(heights, successes, f)
    except ValueError as err:
        raise SystemExit(f"{path}: {err}") from None
    return {"run": path.parent.name, "attack": result.get("attack"), "seed": result["seed"],
            "bins": bins}


def table(rows: list[dict]) -> str:
    names = [name for name, _, _ in BINS] + ["all"]
    lines = ["| run | test seed | " + " | ".join(f"{n} goals: success / f (episodes)"
                                              if n != "all" else "all: success / f"
                                              for n in names) + " |",
             "| --- | --- | " + " | ".join("---" for _ in names) + " |"]
    for r in rows:
        cells = []
        for n in names:
            b = r["bins"][n]
            if b["episodes"] == 0:
                cells.append("-")
            elif n == "all":
                cells.append(f"{b['success']:.2f} / {b['f']:.4f}")
            else:
                cells.append(f"{b['success']:.2f} / {b['f']:.4f} ({b['episodes']})")
        lines.append(f"| {r['run']} | {r['seed']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--records", default="docs/table2/tuned/runs")
    p.add_argument("--attack", default="mixed")
    p.add_argument("--json", default=None, help="also write the rows to this file")
    args = p.parse_args(argv)
    files = sorted(Path(args.records).glob(f"*_{TASK}_s*/eval_{args.attack}.json"))
    if not files:
        raise SystemExit(f"no {args.records}/*_{TASK}_s*/eval_{args.attack}.json")
    rows = [record_row(path) for path in files]
    print(table(rows), end="")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
