"""Breakdown curves: success and robustness of every
released policy of a task against the budget multiple, under one attack.

    python sota-check/breakdown.py --task Reach --attack strongest --scales 1,2,4,8,16,32 --dry-run
    python sota-check/breakdown.py --task Push --attack mixed --scales 1,4,16,32,64 \
        [--methods td3_her,rgcrl] [--seeds 0] [--episodes 20] [--out docs/table2/breakdown]
        [--models models/ablations/action_l2]

For each ``<models>/<task>/<method>_s<seed>.pt`` (``--models``, default ``models``; an
ablation's folder such as ``models/ablations/action_l2`` works too) it runs the Table II
protocol at every multiple in one evaluation (``python -m rgcrl_trl.evaluate MODEL --attack A
--budget-scales S --budget-episodes N --seed 123456+seed --attack-config
recipes/config_rgcrl.yaml --json``; the budget of the recipes' ``attack`` section times each
multiple), into
``<out>/<task>/<attack>/<method>_s<seed>.json`` (skipped when it exists: a curve is extended
by rerunning with more multiples only if its JSON is removed). It then pools each method over
seeds x episodes into ``<out>/<task>/<attack>/breakdown.csv`` and ``breakdown.md``, and draws
``<out>/<task>_<attack>.png`` (success and f against the multiple, log scale): where each
method breaks, and whether RGCRL's lower f buys success under larger attacks.

What it does not do: it does not train (the policies must be released), and ``learned:`` is
not a valid attack here (an adversary is trained at one budget).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "sota-check"))
from audit import select  # noqa: E402  (the released policies of a task)

from rgcrl_trl.sweep.pool import add_budget, budget_rows, write_csv  # noqa: E402


def command(path: Path, seed: int, attack: str, scales: list[float], episodes: int,
            json_out: Path) -> list[str]:
    return [sys.executable, "-m", "rgcrl_trl.evaluate", str(path), "--attack", attack,
            "--episodes", str(episodes), "--budget-episodes", str(episodes),
            "--budget-scales", ",".join(f"{s:g}" for s in scales), "--seed", str(123_456 + seed),
            "--attack-config", str(ROOT / "recipes" / "config_rgcrl.yaml"), "--json", str(json_out)]


def pool(results: dict, task: str) -> list[dict]:
    """``results[method] = [eval JSON, ...]`` -> one row per (method, multiple), pooled over
    seeds x episodes, as the sweep pools its budget curve (the rows of
    :func:`rgcrl_trl.sweep.figures.plot_budget`)."""
    groups = {(task, method): {"budget": {}} for method in sorted(results)}
    for (_, method), g in groups.items():
        for result in results[method]:
            add_budget(g["budget"], result)
    return budget_rows(groups)


def table(rows: list[dict]) -> str:
    lines = ["| method | multiple | seeds | episodes | success | robustness (f) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['method']} | {r['scale']:g} | {r['seeds']} | {r['episodes']} | "
                     f"{r['success']:.3f} ± {r['success_std']:.3f} | "
                     f"{r['robustness']:.4f} ± {r['robustness_std']:.4f} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="Reach")
    p.add_argument("--attack", default="strongest")
    p.add_argument("--scales", default="1,2,4,8,16,32")
    p.add_argument("--methods", default=None, help="comma-separated (default: every released one)")
    p.add_argument("--seeds", default=None, help="comma-separated (default: every released one)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--out", default="docs/table2/breakdown")
    p.add_argument("--models", default=str(ROOT / "models"),
                   help="the folder of released policies, DIR/<task>/<method>_s<seed>.pt")
    p.add_argument("--dry-run", action="store_true")
    args = p.parse_args(argv)
    if args.attack.startswith("learned:"):
        p.error("a learned adversary is trained at one budget: use sota-check/audit.py --learned")
    try:
        scales = [float(s) for s in args.scales.split(",") if s.strip()]
    except ValueError:
        p.error(f"--scales must be comma-separated numbers, got {args.scales!r}")
    if not scales or any(not (s > 0) for s in scales):
        p.error(f"--scales must be numbers > 0, got {args.scales!r}")
    models_dir = Path(args.models).resolve()
    if not models_dir.is_dir():
        p.error(f"--models {args.models!r} is not a folder")
    found = select(args.task, args.methods, args.seeds, models_dir)
    if not found:
        p.error(f"no released policy under {args.models}/{args.task}/ matches")
    out = Path(args.out).resolve() / args.task / args.attack
    results: dict = {}
    for method, seed, path in found:
        js = out / f"{method}_s{seed}.json"
        cmd = command(path, seed, args.attack, scales, args.episodes, js)
        if args.dry_run:  # what a run would do: the evaluations still missing
            print(("# done, skipped: " if js.is_file() else "") + " ".join(cmd))
            continue
        if not js.is_file():
            out.mkdir(parents=True, exist_ok=True)
            print(f"[breakdown] {method} s{seed}: {args.attack} at {args.scales}", flush=True)
            if subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL).returncode != 0:
                print(f"[breakdown] failed: {' '.join(cmd)}", file=sys.stderr)
                return 1
        results.setdefault(method, []).append(json.loads(js.read_text()))
    if args.dry_run:
        return 0
    rows = pool(results, args.task)
    (out / "breakdown.md").write_text(table(rows))
    from rgcrl_trl.sweep.figures import plot_budget
    write_csv(rows, out / "breakdown.csv")
    plot_budget(rows, out.parent.parent / f"{args.task}_{args.attack}.png", attack=args.attack,
                log_x=True)
    print((out / "breakdown.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
