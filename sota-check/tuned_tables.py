"""Write the tuned protocol's Table II and its per-run table into the docs, from the records.

    python sota-check/tuned_tables.py            # print both tables
    python sota-check/tuned_tables.py --write    # replace them in the docs
    python sota-check/tuned_tables.py --check    # exit 1 if a doc differs from the records

* Table II (tuned): the first table under ``## Table II (tuned protocol)`` of ``README.md``
  and ``docs/results.md``, from the sweep's reports ``docs/table2/tuned/table2.csv`` (mixed
  attack) and ``docs/table2/tuned/strongest/table2.csv``. A cell is ``mixed / strongest
  (paper)``, both pooled over seeds at 1x; the lowest mixed f of a task is bold.
* the per-run table of ``docs/table2/tuned/README.md`` (header ``| run | commit |``), one row
  per record under ``docs/table2/tuned/runs/``: ``summary.json`` gives the commit,
  ``eval_mixed.json`` the clean, mixed 1x and mixed 16x figures, ``eval_strongest.json``
  (where the run was tested under ``strongest``) the ``strongest`` 1x figures.
* the learning-speed table of the same doc (header ``| run | 10-epoch clean mean at``), one
  row per Push and PickAndPlace record: the curve in its ``summary.json`` at the marks of
  ``sota-check/curve_marks.py``, and from when its 10-epoch clean mean passes 0.95.

Regenerate the reports with ``python -m rgcrl_trl.sweep ... --only-report`` first (the commands
are in ``docs/table2/tuned/README.md``); this script reads only the files above.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from rgcrl_trl.sweep.pool import LABELS, PAPER_TABLE2, read_csv

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "sota-check"))
import curve_marks  # noqa: E402

TASKS = ("Reach", "Push", "PickAndPlace")
HEADING = "## Table II (tuned protocol)"
TABLE2_DOCS = ("README.md", "docs/results.md")
REPORTS = ("docs/table2/tuned/table2.csv", "docs/table2/tuned/strongest/table2.csv")
RUNS_DOC = "docs/table2/tuned/README.md"
RECORDS = "docs/table2/tuned/runs"
MARKS = (100_000, 200_000, 300_000, 400_000, 500_000, 700_000)
_WINDOW = f"{curve_marks.WINDOW_EPOCHS}-epoch clean mean"
SPEED_HEADER = (f"| run | {_WINDOW} at " + " / ".join(curve_marks.kilo_steps(m) for m in MARKS)
                + f" | {_WINDOW} >= {curve_marks.THRESHOLD:g} from |")
RUN_HEADER = ("| run | commit | clean success | mixed 1x: success / f | `strongest` 1x: success / f "
              "| mixed 16x: success / f (20 episodes) |")


def table2(mixed: list[dict], strongest: list[dict]) -> list[str]:
    """The markdown lines of Table II (tuned)."""
    rows = [{(r["task"], r["method"]): r for r in report} for report in (mixed, strongest)]
    lines = ["| Task | Metric | " + " | ".join(LABELS.values()) + " |",
             "| --- | --- | " + " | ".join("---" for _ in LABELS) + " |"]
    for task in TASKS:
        missing = [m for m in LABELS if (task, m) in rows[0] and (task, m) not in rows[1]]
        if missing:
            raise ValueError(f"{task}: {missing} are in the mixed report but not in the "
                             f"strongest one; test them under `strongest` first")
        lines.append(f"| {task} | seeds | " + " | ".join(
            str(rows[0][(task, m)]["seeds"]) if (task, m) in rows[0] else "0" for m in LABELS)
            + " |")
        for metric, key in (("success", "success"), ("f", "robustness")):
            means = {m: f"{rows[0][(task, m)][key]:.3f}" for m in LABELS if (task, m) in rows[0]}
            lowest = min(means.values(), key=float) if means else None
            cells = []
            for m in LABELS:
                paper = f"({PAPER_TABLE2[(task, m)][key][0]:.3f})"
                if m not in means:
                    cells.append(f"not run yet {paper}")
                    continue
                ours = f"{means[m]} / {rows[1][(task, m)][key]:.3f}"
                bold = metric == "f" and means[m] == lowest
                cells.append(f"**{ours}** {paper}" if bold else f"{ours} {paper}")
            lines.append(f"|  | {metric} | "
                         + " | ".join(cells) + " |")
    return lines


def _at(evaluation: dict, scale: float) -> dict:
    found = [a for a in evaluation["attacked"] if a["scale"] == scale]
    if not found:
        raise ValueError(f"{evaluation.get('checkpoint')}: no attacked test at {scale}x "
                         f"(scales {[a['scale'] for a in evaluation['attacked']]})")
    return found[0]


def _order(run_dir: Path) -> tuple:
    method, rest = next((m, run_dir.name[len(m) + 1:]) for m in LABELS
                        if run_dir.name.startswith(m + "_"))
    task, seed = rest.rsplit("_s", 1)
    return TASKS.index(task), list(LABELS).index(method), int(seed)


def _run_dirs(records: Path) -> list[Path]:
    """The records' run directories, task by task, method by method, seed by seed."""
    return sorted((d for d in records.iterdir() if d.is_dir()), key=_order)


def run_table(records: Path) -> list[str]:
    """The markdown lines of the per-run table, task by task, method by method, seed by seed."""
    lines = [RUN_HEADER, "| --- | --- | --- | --- | --- | --- |"]
    for run_dir in _run_dirs(records):
        summary = json.loads((run_dir / "summary.json").read_text())
        mixed = json.loads((run_dir / "eval_mixed.json").read_text())
        one, sixteen = _at(mixed, 1.0), _at(mixed, 16.0)
        strongest_file = run_dir / "eval_strongest.json"
        strongest = "-"
        if strongest_file.exists():
            st = _at(json.loads(strongest_file.read_text()), 1.0)
            strongest = f"{st['success_rate']:.2f} / {st['robustness']:.4f}"
        lines.append(f"| `{run_dir.name}` | `{summary['commit']}` | "
                     f"{mixed['clean']['success_rate']:.2f} | "
                     f"{one['success_rate']:.2f} / {one['robustness']:.4f} | {strongest} | "
                     f"{sixteen['success_rate']:.2f} / {sixteen['robustness']:.3f} |")
    return lines


def speed_table(records: Path) -> list[str]:
    """The markdown lines of the learning-speed table: the Push and PickAndPlace records'
    curves (``summary.json``), at :data:`MARKS` and where they pass 0.95."""
    lines = [SPEED_HEADER, "| --- | --- | --- |"]
    window = curve_marks.WINDOW_EPOCHS
    for run_dir in _run_dirs(records):
        if _order(run_dir)[0] == TASKS.index("Reach"):
            continue
        curve = json.loads((run_dir / "summary.json").read_text())["curve"]
        curve_marks.check_curve(curve, str(run_dir / "summary.json"))
        means = [curve_marks.mean_at(curve, m, window) for m in MARKS]
        passed = curve_marks.passes_from(curve, curve_marks.THRESHOLD, window)
        lines.append(f"| `{run_dir.name}` | "
                     + " / ".join("-" if v is None else f"{v:.2f}" for v in means)
                     + f" | {'never' if passed is None else curve_marks.kilo_steps(passed)} |")
    return lines


def replace_table(text: str, after: str, table: list[str]) -> str:
    """``text`` with the first markdown table after the line ``after`` (or, when ``after``
    is a table header, the table it starts) replaced by ``table``."""
    lines = text.splitlines()
    starts = [i for i, line in enumerate(lines) if line.startswith(after)]
    if not starts:
        raise ValueError(f"no line starting {after!r}")
    start = starts[0] if after.startswith("|") else next(
        i for i in range(starts[0] + 1, len(lines)) if lines[i].startswith("|"))
    end = start
    while end < len(lines) and lines[end].startswith("|"):
        end += 1
    return "\n".join(lines[:start] + table + lines[end:]) + ("\n" if text.endswith("\n") else "")


def tables(root: Path = ROOT) -> tuple[list[str], list[str], list[str]]:
    """Table II (tuned), the per-run table and the learning-speed table, from the reports and
    records under ``root``."""
    return (table2(*(read_csv(root / r) for r in REPORTS)), run_table(root / RECORDS),
            speed_table(root / RECORDS))


def updated_docs(root: Path = ROOT, written: tuple | None = None) -> dict[Path, str]:
    """``{doc: its text with the tables written from the records}`` (``written``: the
    :func:`tables` already built)."""
    table2_lines, run_lines, speed_lines = written or tables(root)
    out = {root / d: replace_table((root / d).read_text(), HEADING, table2_lines)
           for d in TABLE2_DOCS}
    runs_doc = root / RUNS_DOC
    text = replace_table(runs_doc.read_text(), "| run | commit |", run_lines)
    out[runs_doc] = replace_table(text, f"| run | {_WINDOW} at", speed_lines)
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--write", action="store_true", help="replace the tables in the docs")
    mode.add_argument("--check", action="store_true", help="exit 1 if a doc is out of date")
    p.add_argument("--root", type=Path, default=ROOT, help="the repository to read and write")
    args = p.parse_args(argv)
    written = tables(args.root)
    if not (args.write or args.check):
        print("\n\n".join("\n".join(table) for table in written))
        return 0
    docs = updated_docs(args.root, written)
    stale = [d for d, text in docs.items() if d.read_text() != text]
    if args.write:
        for doc in stale:
            doc.write_text(docs[doc])
        print(f"rewrote {[str(d.relative_to(args.root)) for d in stale] or 'nothing'}")
    else:
        if stale:
            print(f"out of date: {[str(d.relative_to(args.root)) for d in stale]}; "
                  f"run python sota-check/tuned_tables.py --write")
            return 1
        print("the tables are the records")
    return 0


if __name__ == "__main__":
    sys.exit(main())
