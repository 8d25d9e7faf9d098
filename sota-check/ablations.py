"""RGCRL ablations on Reach: which parts matter for robustness and success?

    python sota-check/ablations.py --dry-run                # print the sweep commands
    python sota-check/ablations.py [--seeds 0,1,2] [--only omega0,beta0.05] [--out runs/ablations]
    python sota-check/ablations.py --report-only            # docs/ablations/ from what is there

Each variant is the RGCRL recipe with a few overrides, trained and tested by the sweep
(``python -m rgcrl_trl.sweep``) with the Table II protocol (100 test episodes, the recipe's
current mixed attack as the *test* attack for every variant, also for those that train
against another one), into ``<out>/<variant>``. The report pools each variant over seeds x
episodes (``docs/ablations/<variant>/table2.csv``) and writes one summary table,
``docs/ablations/ablations.md``.

Variants (``VARIANTS``):

* ``default``: the recipe as it is (mixed attack, omega = 0.1, dual step, beta = 0.015);
* ``omega0`` / ``omega1``: white-box only / black-box only as the training attack;
* ``fixed_lambda0.1`` / ``1`` / ``10``: no dual step (``rgcac.lr_lambda=0``), lambda fixed at
  that value: a plain robustness regulariser, as SA-style training;
* ``beta0.005`` / ``beta0.05``: the constraint's bound (0.015 is the default);
* ``random_noise``: trained against uniform noise of the same budget instead of an attack;
* ``robust_goals_desired``: the robustness term and the dual step on the transitions that
  kept their own goal only (``rgcac.robust_goals=desired``).

``--task Push --epochs 200`` runs the same variants on Push (the Table I epochs there).
"""
from __future__ import annotations

import argparse
import csv
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

VARIANTS = {
    "default": [],
    "omega0": ["attack.omega=0.0"],
    "omega1": ["attack.omega=1.0"],
    "fixed_lambda0.1": ["rgcac.lr_lambda=0.0", "rgcac.lambda_init=0.1"],
    "fixed_lambda1": ["rgcac.lr_lambda=0.0", "rgcac.lambda_init=1.0"],
    "fixed_lambda10": ["rgcac.lr_lambda=0.0", "rgcac.lambda_init=10.0"],
    "beta0.005": ["rgcac.beta=0.005"],
    "beta0.05": ["rgcac.beta=0.05"],
    "random_noise": ["rgcac.train_attack=random"],
    "robust_goals_desired": ["rgcac.robust_goals=desired"],
}


def sweep_command(variant: str, seeds: str, out: Path, report: Path, task: str = "Reach",
                  epochs: int | None = None) -> list[str]:
    return [sys.executable, "-m", "rgcrl_trl.sweep", "--methods", "rgcrl", "--tasks", task,
            "--seeds", seeds, "--out", str(out / variant), "--episodes", "100",
            "--budget-scales", "1", "--report-dir", str(report / variant), *VARIANTS[variant],
            *([f"collector.epochs={epochs}"] if epochs else [])]


def summary(variants, report: Path) -> str:
    """One markdown row per variant from its pooled ``table2.csv``."""
    lines = ["| variant | overrides | seeds | clean success | attacked success | robustness (Eq. 4) |",
             "| --- | --- | --- | --- | --- | --- |"]
    for v in variants:
        path = report / v / "table2.csv"
        rows = list(csv.DictReader(path.open())) if path.is_file() and path.stat().st_size else []
        if not rows:
            lines.append(f"| {v} | {' '.join(VARIANTS[v]) or '-'} | 0 | | | |")
            continue
        r = rows[0]
        f = lambda k: f"{float(r[k]):.3f} ± {float(r[k + '_std']):.3f}"  # noqa: E731
        lines.append(f"| {v} | {' '.join(VARIANTS[v]) or '-'} | {r['seeds']} | "
                     f"{f('clean_success')} | {f('success')} | {f('robustness')} |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--task", default="Reach")
    parser.add_argument("--epochs", type=int, default=None,
                        help="collector.epochs (default: the recipe's, 10)")
    parser.add_argument("--only", default=",".join(VARIANTS), help="comma-separated variants")
    parser.add_argument("--out", default="runs/ablations")
    parser.add_argument("--report-dir", default="docs/ablations")
    parser.add_argument("--dry-run", action="store_true", help="print the commands only")
    parser.add_argument("--report-only", action="store_true", help="no training, report only")
    args = parser.parse_args(argv)
    variants = [v.strip() for v in args.only.split(",") if v.strip()]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        parser.error(f"unknown variants {unknown}; valid: {list(VARIANTS)}")
    out, report = Path(args.out), Path(args.report_dir)
    for v in variants:
        cmd = sweep_command(v, args.seeds, out, report, args.task, args.epochs)
        if args.report_only:
            cmd.insert(cmd.index("--report-dir"), "--only-report")
        print(" ".join(cmd), flush=True)
        if not args.dry_run and subprocess.run(cmd, cwd=ROOT).returncode != 0:
            print(f"[ablations] {v}: the sweep failed", file=sys.stderr)
            return 1
    if not args.dry_run:
        report.mkdir(parents=True, exist_ok=True)
        (report / "ablations.md").write_text(summary(variants, report))
        print((report / "ablations.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
