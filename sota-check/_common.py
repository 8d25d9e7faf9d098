"""Shared driver of the sota-check scripts: run a recipe on seeds, append to the report
(docs/sota-check/report.md)."""
from __future__ import annotations

import argparse
import datetime
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
REPORT = ROOT / "docs" / "sota-check" / "report.md"


def run_check(recipe: str, task: str, threshold: float, extra: dict | None = None) -> None:
    """Pass when every seed's final ``success_rate`` >= threshold and, for each
    ``extra[metric] = (threshold, "min" | "max")``, the final metric is above / below it."""
    extra = extra or {}
    parser = argparse.ArgumentParser()
    parser.add_argument("--seeds", default="0,1,2", help="comma-separated, e.g. 0,1,2")
    args, overrides = parser.parse_known_args()
    finals, lines, bad = [], [], []
    for seed in [int(s) for s in args.seeds.split(",")]:
        exp = f"sota_{recipe}_{task}_s{seed}"
        cmd = [sys.executable, str(ROOT / "recipes" / f"{recipe}.py"), f"env.task={task}",
               f"env.seed={seed}", f"logger.exp_name={exp}", "logger.progress_bar=false",
               *overrides]
        t0 = time.time()
        proc = subprocess.run(cmd, cwd=ROOT)
        if proc.returncode != 0:
            lines.append(f"| {recipe} | {task} | {seed} | error (exit {proc.returncode}) | | |")
            finals.append(float("nan"))
            continue
        summary = json.loads((ROOT / "runs" / exp / "summary.json").read_text())
        final = summary["final"]
        success = final["success_rate"]
        finals.append(success)
        seed_ok = success >= threshold
        shown = []
        for metric, (bound, kind) in extra.items():
            value = final[metric]
            seed_ok &= value >= bound if kind == "min" else value <= bound
            shown.append(f"{metric}={value:.4f}")
        if not seed_ok:
            bad.append(seed)
        lines.append(f"| {recipe} | {task} | {seed} | {success:.3f} {' '.join(shown)} | "
                     f"{summary['train_env_steps_per_s']:.1f} | {time.time() - t0:.0f} |")
    ok = not bad and all(f >= threshold for f in finals)
    mean = statistics.fmean(finals)
    spread = statistics.pstdev(finals) if len(finals) > 1 else 0.0
    date = datetime.date.today().isoformat()
    with REPORT.open("a") as fh:
        if REPORT.stat().st_size == 0:
            fh.write("| recipe | task | seed | final success | train env steps/s | wall s |\n"
                     "| --- | --- | --- | --- | --- | --- |\n")
        fh.write("\n".join(lines) + "\n")
        fh.write(f"| {recipe} | {task} | **{'PASS' if ok else 'FAIL'}** ({date}, "
                 f"overrides {overrides or 'none'}) | mean {mean:.3f} +- {spread:.3f} "
                 f"(threshold {threshold}, extra {extra or 'none'}) | | |\n")
    print(f"{recipe} {task}: finals={finals} -> {'PASS' if ok else 'FAIL'}")
    sys.exit(0 if ok else 1)
