"""Training-loop speed of the recipes, side by side in one process (ratios, not absolutes).

    python benchmarks/bench_loop.py [--episodes 10] [--rounds 2] [--recipes td3_her rgcrl]

Each round runs every recipe for ``episodes`` episodes of Reach with the default L = 50
learning steps per episode (evaluation off except one clean episode), alternating the order
between rounds, and prints the training-loop env steps/s of each run and each recipe's median
time per env step relative to the first recipe.
"""
from __future__ import annotations

import argparse
import importlib.util
import statistics
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def load(name):
    spec = importlib.util.spec_from_file_location(name, ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--recipes", nargs="+", default=["td3_her", "rgcrl"])
    p.add_argument("--task", default="Reach")
    args = p.parse_args()
    rates = {r: [] for r in args.recipes}
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.rounds):
            order = args.recipes if k % 2 == 0 else list(reversed(args.recipes))
            for name in order:
                ev = load(name).main([
                    f"env.task={args.task}", "collector.epochs=1",
                    f"collector.episodes_per_epoch={args.episodes}", "eval.episodes=1",
                    "eval.final_episodes=1", "eval.attacked=false", "logger.backend=none",
                    "logger.progress_bar=false", f"logger.out_dir={tmp}",
                    f"logger.exp_name={name}_{k}"])
                rate = ev.train_steps_per_s()
                rates[name].append(rate)
                print(f"round {k} {name}: {rate:.1f} env steps/s", flush=True)
    base = statistics.median(rates[args.recipes[0]])
    print("| recipe | env steps/s (median) | time per env step vs " + args.recipes[0] + " |")
    print("| --- | --- | --- |")
    for name in args.recipes:
        med = statistics.median(rates[name])
        print(f"| {name} | {med:.1f} | {base / med:.2f}x |")


if __name__ == "__main__":
    main()
