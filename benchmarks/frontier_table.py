"""Print the attack frontier of ``benchmarks/attack_frontier.py --json`` as one markdown table.

    python benchmarks/frontier_table.py docs/attacks_frontier.json [more.json ...]

One row per attack variant, one column pair per (task, policy): mean f as a fraction of the
exact vertex optimum, and CPU ms per batch of 256.
"""
import json
import sys
from pathlib import Path


def label(block):
    p = block["policy"]
    if p.endswith(".pt"):
        parts = Path(p).parts
        p = "trained " + (parts[-2] if parts[-1] == "checkpoint.pt" else Path(p).stem)
    return f"{block['task']}, {p}"


def main(paths):
    blocks = [b for path in paths for b in json.load(open(path))]
    names = list(dict.fromkeys(r["attack"] for b in blocks for r in b["rows"]))
    head = ["attack"] + [label(b) for b in blocks] + ["mean ms / batch"]
    print("| " + " | ".join(head) + " |")
    print("| " + " | ".join("---" for _ in head) + " |")
    for name in names:
        cells, ms = [name], []
        for b in blocks:
            row = next((r for r in b["rows"] if r["attack"] == name), None)
            cells.append("" if row is None else f"{row['frac_opt']:.2f}")
            if row is not None:
                ms.append(row["ms"])
        cells.append(f"{sum(ms) / len(ms):.1f}" if ms else "")
        print("| " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main(sys.argv[1:])
