"""Fault injection: SIGKILL a recipe at random moments, resume it each time, check the end.

    python sota-check/fault_injection.py [--recipe td3_her] [--kills 5] [--seed 0]
        [--no-reference] [recipe overrides ...]

Each round starts the recipe (``resume=true`` once a ``state.pt`` exists), waits a random
time, and kills the process group with SIGKILL (no handler runs: the worst case, like a
preempted machine). After ``--kills`` kills the run is left to finish. The script checks that
the run ends with its full env-step count and a loadable final checkpoint and, unless
``--no-reference``, that its weights equal those of an uninterrupted run with the same seed.
It reports, per kill, the env steps reached (read from the progress bar), the env steps the
next process resumed from (``[resume]`` line), the steps lost, and the time from the start of
the next process to its ``[resume]`` line; and appends a summary to docs/sota-check/report.md.
"""
from __future__ import annotations

import argparse
import datetime
import json
import os
import random
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
REPORT = ROOT / "docs" / "sota-check" / "report.md"
BUDGET = ["collector.epochs=8", "collector.episodes_per_epoch=5", "collector.learning_steps=10",
          "eval.episodes=2", "eval.final_episodes=5", "replay.batch_size=64", "threads=1",
          "logger.backend=wandb", "logger.progress_bar=true"]
PROGRESS = re.compile(r"(\d+)/(\d+) \[")
RESUMED = re.compile(r"\[resume\] .*: (\d+) of (\d+) env steps done")


def _run(cmd, log_path, kill_after=None):
    """Run ``cmd`` in its own process group, SIGKILL the group after ``kill_after`` s.

    Returns ``(rc, lines)`` with ``lines = [(seconds since start, text), ...]``; the
    progress bar's carriage-return updates count as lines (universal newlines)."""
    env = {k: v for k, v in os.environ.items() if k != "WANDB_SERVICE"}
    t0 = time.time()
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            env=env, text=True, errors="replace", start_new_session=True)
    lines = []

    def read():
        for line in proc.stdout:
            lines.append((time.time() - t0, line.rstrip()))

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        proc.wait(timeout=kill_after)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    reader.join(timeout=10)
    Path(log_path).write_text("\n".join(f"{t:8.2f} {text}" for t, text in lines))
    return proc.returncode, lines


def main() -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--recipe", default="td3_her")
    parser.add_argument("--kills", type=int, default=5)
    parser.add_argument("--seed", type=int, default=0, help="seed of the kill times")
    parser.add_argument("--min-s", type=float, default=5.0, help="earliest kill after start")
    parser.add_argument("--max-s", type=float, default=30.0, help="latest kill after start")
    parser.add_argument("--no-reference", action="store_true")
    args, overrides = parser.parse_known_args()
    rng = random.Random(args.seed)
    out = Path(tempfile.mkdtemp(prefix="fault_injection_"))
    base = [sys.executable, "-u", str(ROOT / "recipes" / f"{args.recipe}.py"), *BUDGET,
            f"logger.out_dir={out}", *overrides]
    run_dir = out / "run"
    rows, t_start = [], time.time()
    for i in range(args.kills + 1):
        resume = (run_dir / "state.pt").is_file()
        start = _saved_steps(run_dir / "state.pt") if resume else 0  # what this round resumes from
        cmd = [*base, "logger.exp_name=run", *(["resume=true"] if resume else [])]
        kill_after = rng.uniform(args.min_s, args.max_s) if i < args.kills else None
        rc, lines = _run(cmd, out / f"round{i}.log", kill_after)
        reached = [int(m.group(1)) for _, text in lines for m in PROGRESS.finditer(text)]
        resumed = [(t, int(m.group(1))) for t, text in lines if (m := RESUMED.search(text))]
        assert not resumed or resumed[0][1] == start, (resumed, start)
        rows.append({"round": i, "resumed_from": start,
                     "resume_s": round(resumed[0][0], 1) if resumed else None,
                     "reached": max(reached + [start]), "rc": rc,
                     "killed_after_s": kill_after})
        if kill_after is None and rc != 0:
            print("\n".join(text for _, text in lines[-40:]))
            raise SystemExit(f"final round exited {rc}")
        if kill_after is not None and rc == 0:
            print(f"round {i}: the run completed before its kill at {kill_after:.1f} s")
            break
    total_s = time.time() - t_start

    from rgcrl_trl.run_files import load_checkpoint
    summary = json.loads((run_dir / "summary.json").read_text())
    ckpt = load_checkpoint(run_dir / "checkpoint.pt")
    total = summary["config"]["collector"]["epochs"] * summary["config"]["collector"][
        "episodes_per_epoch"] * summary["config"]["env"]["episode_steps"]
    same = None
    if not args.no_reference:
        _run([*base, "logger.exp_name=reference"], out / "reference.log")
        ref = load_checkpoint(out / "reference" / "checkpoint.pt")
        same = all(torch.equal(ref["loss"][k], ckpt["loss"][k]) for k in ref["loss"])
    kills = [r for r in rows if r["killed_after_s"] is not None]
    print("| round | killed after s | env steps reached | next resumed from | steps lost | "
          "next start -> [resume] s |")  # [resume] s: empty when the next round died first
    print("| --- | --- | --- | --- | --- | --- |")
    for r, nxt in zip(kills, rows[1:]):
        lost = r["reached"] - nxt["resumed_from"]
        r["lost"] = lost
        r["resume_s"] = nxt["resume_s"]
        print(f"| {r['round']} | {r['killed_after_s']:.1f} | {r['reached']} | "
              f"{nxt['resumed_from']} | {lost} | {r['resume_s']} |")
    ok = summary["env_steps"] == total and ckpt["counters"]["collected_frames"] == total \
        and (same is None or same)
    line = (f"| fault injection {args.recipe} | {len(kills)} SIGKILLs | **{'PASS' if ok else 'FAIL'}** "
            f"({datetime.date.today()}) | env steps {summary['env_steps']}/{total}, final checkpoint "
            f"loads, weights {'= uninterrupted run' if same else ('differ' if same is False else 'not compared')}; "
            f"steps lost per kill {[r['lost'] for r in kills]}; resume s "
            f"{[r['resume_s'] for r in kills]}; total {total_s:.0f} s | | |\n")
    with REPORT.open("a") as fh:
        fh.write(line)
    print(line)
    return 0 if ok else 1


def _saved_steps(path: Path) -> int:
    from rgcrl_trl.run_files import load_checkpoint
    return int(load_checkpoint(path, kind="state")["trainer"]["state"]["collected_frames"])


if __name__ == "__main__":
    sys.exit(main())
