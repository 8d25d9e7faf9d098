"""Each released policy's re-evaluation (``sweep --policies``, in ``runs/``) against the
evaluation it was released with: the Table II figures in the file's metadata and, where the run
has a record (``docs/runs/<run>/eval_mixed.json``), episode by episode.

    python sota-check/released_compare.py [--runs docs/table2/released/runs] [--models models]
        [--records docs/runs]

Prints one markdown row per policy: clean success, attacked success and f (Eq. 4) at the
budget, as released / re-evaluated, and how many of the test episodes changed outcome.
"""
import argparse
import json
import sys
from pathlib import Path

import torch

from rgcrl_trl.evaluate import attacked_at
from rgcrl_trl.export import policy_summary


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--runs", default="docs/table2/released/runs")
    p.add_argument("--models", default="models")
    p.add_argument("--records", default="docs/runs")
    args = p.parse_args(argv)
    print("| policy | trained at | clean (released / now) | attacked | f | episodes changed "
          "(clean, attacked) | f per episode identical |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for path in sorted(Path(args.runs).glob("*/eval_mixed.json")):
        method, task, seed = path.parent.name.rsplit("_", 2)
        released = Path(args.models) / task / f"{method}_{seed}.pt"
        if not released.is_file():
            sys.exit(f"{path}: no released policy {released} to compare it with")
        meta = torch.load(released, weights_only=True)
        result = json.loads(path.read_text())
        # the figures a release records (export.policy_summary), of the file and of now
        old, new = meta["evaluation"], policy_summary(result)
        at1 = attacked_at(result, 1.0)
        changed, same_f = "-", "-"
        record = Path(args.records) / path.parent.name / "eval_mixed.json"
        if record.is_file():
            rec = json.loads(record.read_text())
            rec1 = attacked_at(rec, 1.0)
            flips = [sum(x != y for x, y in zip(a, b)) for a, b in
                     ((rec["clean"]["successes"], result["clean"]["successes"]),
                      (rec1["successes"], at1["successes"]))]
            changed = f"{flips[0]}, {flips[1]}"
            same_f = "yes" if rec1["robustness_per_episode"] == at1["robustness_per_episode"] else "no"
        print(f"| {task}/{method}_{seed} | `{meta['commit']}` "
              + "".join(f"| {old[k]:{fmt}} / {new[k]:{fmt}} " for k, fmt in
                        (("clean_success", ".2f"), ("attacked_success", ".2f"),
                         ("robustness", ".4f")))
              + f"| {changed} | {same_f} |")


if __name__ == "__main__":
    main()
