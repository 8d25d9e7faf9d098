"""Figures: Fig. 3 (training curves), Fig. 5 / 6 (test success / robustness bars) and the
budget curve, as PNGs (matplotlib, the optional extra ``pip install -e .[report]``)."""
from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path

from .pool import _label

#: one colour per method in every figure (matplotlib's first four), so that panels compare
METHOD_COLORS = {"td3_her": "tab:red", "sac_her": "tab:green", "rddpg_her": "tab:blue",
                 "rgcrl": "tab:orange"}


def method_label(method: str, pts: Sequence[dict]) -> str:
    """A legend entry: the method's name and the most seeds any of its rows pools (rows read
    back from a CSV hold their counts as strings); the bare name when no row counts seeds."""
    n = max((int(float(r.get("seeds") or 0)) for r in pts), default=0)
    if not n:
        return _label(method)
    return f"{_label(method)} ({n} seed{'' if n == 1 else 's'})"


def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise ImportError("the sweep's figures need matplotlib: pip install -e '.[report]'"
                          ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_curves(rows: Sequence[dict], path: Path) -> None:
    """Fig. 3: clean test success vs epoch, mean ± std over seeds, one panel per task
    (``rows`` as :func:`rgcrl_trl.sweep.pool.curve_rows` makes them)."""
    plt = _pyplot()
    tasks = list(dict.fromkeys(r["task"] for r in rows)) or ["(no curve)"]
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.5), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for method in dict.fromkeys(r["method"] for r in rows if r["task"] == task):
            pts = sorted((r for r in rows if r["task"] == task and r["method"] == method),
                         key=lambda r: r["epoch"])
            epochs = [r["epoch"] for r in pts]
            mean = [r["success"] for r in pts]
            std = [r["success_std"] for r in pts]
            line, = ax.plot(epochs, mean, color=METHOD_COLORS.get(method),
                            label=method_label(method, pts))
            ax.fill_between(epochs, [m - s for m, s in zip(mean, std)],
                            [m + s for m, s in zip(mean, std)], color=line.get_color(), alpha=0.2)
        ax.set(title=task, xlabel="epoch", ylabel="success rate (clean test)", ylim=(-0.05, 1.05))
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_bars(rows: Sequence[dict], key: str, path: Path, ylabel: str) -> None:
    """Fig. 5 (``key="success"``) / Fig. 6 (``"robustness"``): per task, one bar per method
    (pooled mean, std as error bar), the paper's value as a marker."""
    plt = _pyplot()
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {(r["task"], r["method"]): r for r in rows}
    width = 0.8 / max(len(methods), 1)
    fig, ax = plt.subplots(figsize=(1.8 + 1.6 * len(tasks) * max(len(methods), 1) / 2, 3.5))
    for j, m in enumerate(methods):
        xs = [i + (j - (len(methods) - 1) / 2) * width for i in range(len(tasks))]
        vals = [by[(t, m)][key] if (t, m) in by else math.nan for t in tasks]
        errs = [by[(t, m)][f"{key}_std"] if (t, m) in by else 0.0 for t in tasks]
        ax.bar(xs, vals, width, yerr=errs, capsize=3, label=_label(m), color=METHOD_COLORS.get(m))
        paper = [by[(t, m)][f"paper_{key}"] if (t, m) in by else math.nan for t in tasks]
        ax.plot(xs, paper, "_", color="black", markersize=14, markeredgewidth=2,
                label="paper (Table II)" if j == 0 else None)
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylabel(ylabel)
    if key == "success":
        ax.set_ylim(0, 1.05)
    ax.legend(fontsize=8, ncol=2, loc="lower center", bbox_to_anchor=(0.5, 1.0))
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _standard_error(row: dict, key: str) -> float:
    """``std / sqrt(episodes)`` of a pooled row (the std over episodes of a 0/1 success is
    about 0.5 whatever the method, so it says nothing about the mean)."""
    return float(row[f"{key}_std"]) / math.sqrt(max(int(row["episodes"]), 1))


def plot_budget(rows: Sequence[dict], path: Path, *, attack: str = "", log_x: bool = False
                ) -> None:
    """Success (top) and robustness (bottom) against the budget multiple, per task, with
    standard-error bars and each method's seed count in the legend (``attack`` names the
    attack in the labels; ``log_x`` for multiples spanning decades)."""
    plt = _pyplot()
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.5 * len(tasks), 6), squeeze=False)
    for col, task in enumerate(tasks):
        for method in dict.fromkeys(r["method"] for r in rows if r["task"] == task):
            pts = sorted((r for r in rows if r["task"] == task and r["method"] == method),
                         key=lambda r: r["scale"])
            xs = [r["scale"] for r in pts]
            label = method_label(method, pts)
            for row, key in enumerate(("success", "robustness")):
                axes[row][col].errorbar(xs, [r[key] for r in pts],
                                        yerr=[_standard_error(r, key) for r in pts],
                                        marker="o", capsize=3, label=label,
                                        color=METHOD_COLORS.get(method))
        under = f"attacked: {attack}" if attack else "attacked"
        axes[0][col].set(title=task, ylabel=f"success rate ({under})", ylim=(-0.05, 1.1))
        axes[1][col].set(xlabel="budget multiple (bars: standard error)",
                         ylabel="robustness, Eq. 4 (lower is better)")
        if log_x:
            for row in range(2):
                axes[row][col].set_xscale("log", base=2)
        axes[0][col].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
