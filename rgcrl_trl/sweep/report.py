"""The report folder: ``table2.md``, ``table2.csv``, ``budget.csv``, ``curves.csv`` and the PNGs
of a sweep (the CSVs hold every number the figures draw, so :mod:`.merge` can combine the
reports of sweeps run apart)."""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from .figures import plot_bars, plot_budget, plot_curves
from .planning import Run
from .pool import budget_rows, collect, curve_rows, format_table2, table2_rows, write_csv


def write_report(runs: Sequence[Run], report_dir, attack: str = "mixed") -> dict[str, Path]:
    """Write ``table2.md``, ``table2.csv``, ``budget.csv``, ``curves.csv`` and the figures;
    returns the paths."""
    groups = collect(runs, attack)
    rows = [{"task": r["task"], "method": r["method"], "attack": attack, **r}
            for r in table2_rows(groups) if r["seeds"] > 0]
    return draw_report(rows, budget_rows(groups), curve_rows(groups), report_dir, attack)


def draw_report(rows: Sequence[dict], brows: Sequence[dict], crows: Sequence[dict], report_dir,
                attack: str = "mixed") -> dict[str, Path]:
    """The report folder from its rows: Table II (``rows``), the budget curve (``brows``) and
    Fig. 3's points (``crows``); returns the paths."""
    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    paths = {name: report_dir / name for name in
             ("table2.md", "table2.csv", "budget.csv", "curves.csv")}
    paths["table2.md"].write_text(format_table2(rows, attack) if rows else
                                  "No evaluated run yet.\n")
    write_csv(rows, paths["table2.csv"])
    write_csv(brows, paths["budget.csv"])
    write_csv(crows, paths["curves.csv"])
    figures = {}
    if crows:
        figures["fig3_training_curves.png"] = lambda p: plot_curves(crows, p)
    if rows:
        figures["fig5_success.png"] = lambda p: plot_bars(rows, "success", p,
                                                          f"success rate under {attack}")
        figures["fig6_robustness.png"] = lambda p: plot_bars(
            rows, "robustness", p, "robustness, Eq. 4 (lower is better)")
    if brows:
        figures["budget_sweep.png"] = lambda p: plot_budget(brows, p, attack=attack)
    for name, draw in figures.items():
        paths[name] = report_dir / name
        draw(paths[name])
    return paths
