"""Markdown table of a run's learning curve in windows of epochs (the curve tables of docs/results.md):

    python sota-check/curves_summarize.py docs/curves/rgcrl_Push_s0.json --window 10

For every window: mean and range of the clean test success and, where the run evaluated under
the attack, the mean attacked success, the mean robustness (Eq. 4) and the last lambda.
"""
import argparse
import json
import statistics
from pathlib import Path


def rows(curve: list[dict], window: int) -> list[str]:
    out = []
    for start in range(0, len(curve), window):
        part = curve[start:start + window]
        clean = [r["eval/success_rate"] for r in part]
        cells = [f"{part[0]['epoch']}-{part[-1]['epoch']}", f"{part[-1]['env_steps']:,}",
                 f"{statistics.fmean(clean):.2f}", f"{min(clean):.1f}-{max(clean):.1f}"]
        if "eval_attacked/success_rate" in part[0]:
            cells += [f"{statistics.fmean(r['eval_attacked/success_rate'] for r in part):.2f}",
                      f"{statistics.fmean(r['eval_attacked/robustness'] for r in part):.3f}"]
        if "train/lambda" in part[-1]:
            cells.append(f"{part[-1]['train/lambda']:.2f}")
        out.append("| " + " | ".join(cells) + " |")
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("progress", help="a run's progress.json or summary.json (its 'curve')")
    p.add_argument("--window", type=int, default=10, help="epochs per row (default 10)")
    args = p.parse_args()
    if args.window < 1:
        p.error(f"--window must be >= 1, got {args.window}")
    curve = json.loads(Path(args.progress).read_text())["curve"]
    if not curve:
        p.error(f"{args.progress}: the curve is empty")
    head = ["epochs", "env steps at end", "mean clean success", "range"]
    if "eval_attacked/success_rate" in curve[0]:
        head += ["mean attacked success", "mean robustness"]
    if "train/lambda" in curve[-1]:
        head.append("lambda at end")
    print("| " + " | ".join(head) + " |")
    print("| " + " | ".join("---" for _ in head) + " |")
    print("\n".join(rows(curve, args.window)))


if __name__ == "__main__":
    main()
