"""One Table II from the reports of sweeps run apart (e.g. one task per machine or worktree).

    python -m rgcrl_trl.sweep --merge docs/table2/Reach,docs/table2/Push --report-dir docs/table2

Each folder is a sweep's report (:func:`rgcrl_trl.sweep.report.write_report`). Its rows are
already pooled over seeds x episodes per ``(task, method)``, so putting the rows of different
tasks side by side is exact; the merged folder gets the same files (``table2.md`` / ``.csv``,
``budget.csv``, ``curves.csv``, Fig. 3, 5, 6 and the budget figure) drawn from them. A
``(task, method)`` in two folders is an error: pooling it again would need the episodes, so
rerun the sweep of that task over all its runs instead.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from .pool import read_csv
from .report import draw_report


def _rows(folder: Path, name: str, required: bool) -> list[dict]:
    path = folder / name
    if not path.is_file():
        if required:
            raise ValueError(f"{folder} is not a sweep report: it has no {name}")
        return []
    rows = read_csv(path) if path.stat().st_size else []
    if rows and not {"task", "method"} <= set(rows[0]):
        raise ValueError(f"{path} is not a sweep report's CSV: it has no task / method column")
    return rows


def merge_reports(folders: Sequence, report_dir, attack: str = "mixed") -> dict[str, Path]:
    """Write the report of ``folders`` together into ``report_dir``; returns the paths."""
    rows, brows, crows, seen = [], [], [], {}
    for folder in map(Path, folders):
        table = [{"task": r["task"], "method": r["method"], "attack": r.get("attack", attack),
                  **r} for r in _rows(folder, "table2.csv", required=True)]
        for r in table:
            key = (r["task"], r["method"])
            if key in seen:
                raise ValueError(f"{key[1]} on {key[0]} is in both {seen[key]} and {folder}; "
                                 "merge only reports of different (task, method)")
            seen[key] = folder
            if r["attack"] != attack:  # a report made before the column is taken as told
                raise ValueError(f"{folder}: {key[1]} on {key[0]} was tested under "
                                 f"{r['attack']!r}, not {attack!r}")
        rows += table
        keys = {(r["task"], r["method"]) for r in table}
        brows += [r for r in _rows(folder, "budget.csv", False) if (r["task"], r["method"]) in keys]
        crows += [r for r in _rows(folder, "curves.csv", False) if (r["task"], r["method"]) in keys]
    if not rows:
        raise ValueError(f"no Table II row in {', '.join(map(str, folders))}")
    return draw_report(rows, brows, crows, report_dir, attack)
