"""Does the Table II attack lower a method's success beyond the test's noise? Episode by episode.

    python sota-check/flips.py [--records docs/runs] [--task Push]

The clean and the attacked test of a run play the same episodes (same test seed), so each
episode is a pair. Per run and pooled per method, it prints how many clean successes the attack
turned into failures ("lost") and how many failures into successes ("gained"), and an exact
two-sided sign test on those discordant episodes: p is the chance of a split at least this
uneven if the attack changed outcomes at random.
"""
import argparse
import json
from collections import defaultdict
from math import comb
from pathlib import Path

from rgcrl_trl.evaluate import attacked_at


def sign_test(lost: int, gained: int) -> float:
    """Exact two-sided binomial test of lost vs gained at p = 1/2."""
    n, k = lost + gained, max(lost, gained)
    if n == 0:
        return 1.0
    return min(1.0, 2 * sum(comb(n, i) for i in range(k, n + 1)) / 2 ** n)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--records", default="docs/runs")
    p.add_argument("--task", default="Push")
    p.add_argument("--attack", default="mixed")
    args = p.parse_args(argv)
    files = sorted(Path(args.records).glob(f"*_{args.task}_s*/eval_{args.attack}.json"))
    if not files:
        raise SystemExit(f"no {args.records}/*_{args.task}_s*/eval_{args.attack}.json")
    pooled = defaultdict(lambda: [0, 0, 0])
    print("| run | episodes | lost | gained | sign test p |")
    print("| --- | --- | --- | --- | --- |")
    for path in files:
        result = json.loads(path.read_text())
        clean = result["clean"]["successes"]
        row = attacked_at(result, 1.0)
        if row is None:
            raise SystemExit(f"{path}: no attacked test at the budget (scale 1)")
        attacked = row["successes"]
        if len(clean) != len(attacked):
            raise SystemExit(f"{path}: {len(clean)} clean episodes, {len(attacked)} attacked")
        lost = sum(1 for c, a in zip(clean, attacked) if c and not a)
        gained = sum(1 for c, a in zip(clean, attacked) if a and not c)
        method = path.parent.name.rsplit("_", 2)[0]
        for i, v in enumerate((len(clean), lost, gained)):
            pooled[method][i] += v
        print(f"| {path.parent.name} | {len(clean)} | {lost} | {gained} | {sign_test(lost, gained):.2f} |")
    for method, (n, lost, gained) in sorted(pooled.items()):
        print(f"| **{method}, pooled** | {n} | {lost} | {gained} | {sign_test(lost, gained):.2f} |")


if __name__ == "__main__":
    main()
