"""One row per screening run of the tuned-protocol study (docs/tuned.md): learning, lifting,
robustness and cost, read from the run's own files while it trains or after it ends.

    python sota-check/screening.py /work/runs/screen_rgcrl_PickAndPlace_anchor_s0 [RUN_DIR ...]
        [--last 10] [--episodes 100] [--json docs/curves/screening.json]

Per run directory (a recipe's ``<out_dir>/<exp_name>``):

* from its ``progress.json`` curve: the epoch and env steps reached, clean and attacked success
  and f (``eval_attacked/robustness``) averaged over the last ``--last`` evaluated epochs (each
  epoch's test is 10 seeded episodes, so a mean over epochs is steadier than one epoch), the
  latest lambda (RGCRL), and the training's wall time and env steps per second;
* from its ``state.pt`` (the latest epoch's policy): ``sota-check/grasp.py``'s check on
  ``--episodes`` clean test episodes: the share of episodes in which the cube is lifted and the
  success by goal height (table goals, low air, high air). PickAndPlace runs only.

What it does not do: it does not attack (the attacked figures are the curve's), and it is not
a Table II measurement.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "sota-check"))
from grasp import grasp  # noqa: E402


def curve_summary(curve: list[dict], last: int) -> dict:
    """Means of the last ``last`` evaluated epochs of a recipe's ``progress.json`` curve."""
    if not isinstance(last, int) or last <= 0:
        raise ValueError(f"last must be a positive int, got {last!r}")
    rows = [r for r in curve if "eval/success_rate" in r]
    if not rows:
        raise ValueError("the curve has no evaluated epoch yet")
    tail = rows[-last:]

    def mean(key):
        vals = [r[key] for r in tail if key in r]
        return sum(vals) / len(vals) if vals else None

    final = rows[-1]
    return {"epoch": final["epoch"], "env_steps": final["env_steps"],
            "epochs_averaged": len(tail), "clean": mean("eval/success_rate"),
            "attacked": mean("eval_attacked/success_rate"),
            "f": mean("eval_attacked/robustness"), "lambda": final.get("train/lambda"),
            "elapsed_s": final.get("time/elapsed_s"),
            "env_steps_per_s": final.get("time/train_env_steps_per_s")}


def screen(run_dir: Path, last: int = 10, episodes: int = 100) -> dict:
    run_dir = Path(run_dir)
    progress = run_dir / "progress.json"
    if not progress.is_file():
        raise FileNotFoundError(f"{progress} not found: is {run_dir} a recipe's run directory "
                                "that finished its first epoch?")
    row = {"run": run_dir.name, **curve_summary(json.loads(progress.read_text())["curve"], last)}
    state = run_dir / "state.pt"
    checkpoint = run_dir / "checkpoint.pt"
    policy = state if state.is_file() else checkpoint
    if "PickAndPlace" in run_dir.name and policy.is_file():
        g = grasp(policy, episodes)
        row.update(lift_share=g["lifted_share"], grasp_success=g["success"],
                   **{f"success_{k.replace(' ', '_')}": v["success"] for k, v in g["bins"].items()})
    return row


def _fmt(v, digits=2):
    if v is None:
        return "-"
    return f"{v:.{digits}f}" if isinstance(v, float) else str(v)


def table(rows: list[dict]) -> str:
    lines = ["| run | epoch | env steps | clean (last epochs) | attacked | f | lambda | lifted | "
             "success: table / low air / high air goals | env steps/s |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        goals = " / ".join(_fmt(r.get(f"success_{k}")) for k in ("table", "low_air", "high_air"))
        lines.append(f"| {r['run']} | {r['epoch']} | {r['env_steps']} | {_fmt(r['clean'])} "
                     f"({r['epochs_averaged']}) | {_fmt(r['attacked'])} | {_fmt(r['f'], 3)} | "
                     f"{_fmt(r['lambda'], 3)} | {_fmt(r.get('lift_share'))} | {goals} | "
                     f"{_fmt(r['env_steps_per_s'], 1)} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("runs", nargs="+", type=Path, help="run directories (<out_dir>/<exp_name>)")
    p.add_argument("--last", type=int, default=10, help="evaluated epochs averaged (default 10)")
    p.add_argument("--episodes", type=int, default=100, help="grasp-check episodes (default 100)")
    p.add_argument("--json", type=Path, help="also write the rows here")
    args = p.parse_args(argv)
    for name in ("last", "episodes"):
        if getattr(args, name) <= 0:
            p.error(f"--{name} must be > 0, got {getattr(args, name)}")
    rows = [screen(r, args.last, args.episodes) for r in args.runs]
    print(table(rows), end="")
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
