"""The report folder: ``table2.md``, ``table2.csv``, ``budget.csv`` and the PNGs of a sweep."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from .figures import plot_bars, plot_budget, plot_curves
from .planning import Run
from .pool import budget_rows, collect, format_table2, table2_rows, write_csv


def write_report(runs: Sequence[Run], report_dir, attack: str = "mixed") -> dict[str, Path]:
    """Write ``table2.md``, ``table2.csv``, ``budget.csv`` and the figures; returns the paths."""
    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    groups = collect(runs, attack)
    rows = [r for r in table2_rows(groups) if r["seeds"] > 0]
    brows = budget_rows(groups)
    paths = {"table2.md": report_dir / "table2.md", "table2.csv": report_dir / "table2.csv",
             "budget.csv": report_dir / "budget.csv"}
    paths["table2.md"].write_text(format_table2(rows, attack) if rows else
                                  "No evaluated run yet.\n")
    write_csv(rows, paths["table2.csv"])
    write_csv(brows, paths["budget.csv"])
    figures = {"fig3_training_curves.png": lambda p: plot_curves(groups, p)}
    if rows:
        figures["fig5_success.png"] = lambda p: plot_bars(rows, "success", p,
                                                          f"success rate under {attack}")
        figures["fig6_robustness.png"] = lambda p: plot_bars(
            rows, "robustness", p, "robustness, Eq. 4 (lower is better)")
    if brows:
        figures["budget_sweep.png"] = lambda p: plot_budget(brows, p)
    for name, draw in figures.items():
        paths[name] = report_dir / name
        draw(paths[name])
    return paths
