"""Learned adversaries against the released policies (SA-MDP style), trained and released.

    python sota-check/adversaries.py --dry-run                       # print the commands
    python sota-check/adversaries.py [--task Reach] [--victims td3_her_s0,rgcrl_s0]
        [--sets x1_failure,x1_distance,x4_distance] [--epochs 10] [--out runs/adversaries]

For every victim ``models/<task>/<victim>.pt`` and every set ``x<scale>_<reward>[_sharpen|_director]`` it
trains one adversary with ``recipes/adversary.py`` (``adversary.budget_scale=<scale>``,
``adversary.reward=<reward>``, ``adversary.output_map=sharpen`` / ``director`` with the suffix, ``env.seed`` = the victim's seed, ``collector.epochs``) into
``<out>/<task>/<set>/<victim>`` (resumed from its ``state.pt`` if one is there, skipped when
its ``checkpoint.pt`` exists), then releases it as
``models/adversaries/<task>/<set>/<victim>.pt`` (``python -m rgcrl_trl.export``). The audit
tests every victim under them:

    python sota-check/audit.py --task Reach --learned models/adversaries/Reach/x1_failure,...

each adversary at the budget it was trained at.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SET = re.compile(r"^x(?P<scale>[0-9.]+)_(?P<reward>failure|distance|divergence)(?:_(?P<map>sharpen|director))?$")


def train_command(task: str, victim: str, scale: str, reward: str, epochs: int,
                  run_dir: Path, output_map: str | None = None) -> list[str]:
    seed = victim.rpartition("_s")[2]
    resume = (run_dir / "state.pt").is_file()
    return [sys.executable, str(ROOT / "recipes" / "adversary.py"),
            f"adversary.victim={ROOT / 'models' / task / (victim + '.pt')}",
            f"env.task={task}", f"adversary.budget_scale={scale}", f"adversary.reward={reward}",
            f"collector.epochs={epochs}", f"env.seed={seed}", f"logger.exp_name={run_dir.name}",
            f"logger.out_dir={run_dir.parent}", "logger.backend=csv", "logger.progress_bar=false",
            "threads=1", f"resume={str(resume).lower()}",
            f"adversary.output_map={output_map or 'project'}"]


def export_command(run_dir: Path, dest: Path, commit: str | None) -> list[str]:
    return [sys.executable, "-m", "rgcrl_trl.export", str(run_dir / "checkpoint.pt"), str(dest),
            *(["--commit", commit] if commit else [])]


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="Reach")
    p.add_argument("--victims", default=None,
                   help="comma-separated models/<task>/<victim>.pt names (default: td3_her and "
                        "rgcrl seeds 0-2)")
    p.add_argument("--sets", default="x1_failure,x1_distance,x4_distance",
                   help="comma-separated x<budget scale>_<failure|distance|divergence>[_sharpen|_director] "
                        "(_sharpen, _director: adversary.output_map=sharpen, director)")
    p.add_argument("--epochs", type=int, default=10)
    p.add_argument("--out", default="runs/adversaries")
    p.add_argument("--commit", default=None, help="the commit recorded in the released files")
    p.add_argument("--dry-run", action="store_true")
    args = p.parse_args(argv)
    victims = (args.victims.split(",") if args.victims else
               [f"{m}_s{s}" for s in range(3) for m in ("td3_her", "rgcrl")])
    sets = [s for s in args.sets.split(",") if s]
    bad = [s for s in sets if not SET.match(s)]
    if bad:
        p.error(f"sets {bad} are not of the form x<scale>_<failure|distance|divergence>[_sharpen|_director]")
    missing = [v for v in victims if not (ROOT / "models" / args.task / f"{v}.pt").is_file()]
    if missing:
        p.error(f"no released policy models/{args.task}/<victim>.pt for {missing}")
    if args.epochs < 1:
        p.error(f"--epochs must be >= 1, got {args.epochs}")
    for name in sets:
        m = SET.match(name)
        for victim in victims:
            run_dir = Path(args.out).resolve() / args.task / name / victim
            dest = ROOT / "models" / "adversaries" / args.task / name / f"{victim}.pt"
            steps = [] if (run_dir / "checkpoint.pt").is_file() else \
                [train_command(args.task, victim, m["scale"], m["reward"], args.epochs, run_dir,
                               m["map"])]
            if not dest.is_file():
                steps.append(export_command(run_dir, dest, args.commit))
            for cmd in steps:
                print(" ".join(cmd), flush=True)
                if args.dry_run:
                    continue
                dest.parent.mkdir(parents=True, exist_ok=True)
                if subprocess.run(cmd, cwd=ROOT).returncode != 0:
                    print(f"[adversaries] failed: {' '.join(cmd)}", file=sys.stderr)
                    return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
