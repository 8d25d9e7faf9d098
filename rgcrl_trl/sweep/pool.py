"""Pooling: per-episode results of every seed pooled per (task, method), Table II as markdown
and CSV.

Means and stds are *pooled over seeds x episodes* (:func:`pooled`, ``ddof=0``), which is how
Table II's stds read: its success stds are exactly ``sqrt(p (1 - p))``. The spread over seeds
is beside them: each seed's own mean (``*_by_seed``, in seed order) and the std of those means
(``*_seed_std``), so one collapsed seed shows as itself, not only as a wider pooled std. :func:`collect` reads
the runs' eval JSONs and ``summary.json`` s; :func:`table2_rows` and :func:`budget_rows` are the
rows of ``table2.csv`` and ``budget.csv``, :func:`curve_rows` those of ``curves.csv`` (Fig. 3);
:func:`format_table2` is ``table2.md``; :func:`read_csv` reads any of them back.
"""
from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from pathlib import Path

from rgcrl_trl.protocol import attacked_at

from .planning import Run, _read_json

LABELS = {"td3_her": "TD3-HER", "sac_her": "SAC-HER", "rddpg_her": "RDDPG-HER", "rgcrl": "RGCRL"}

#: Table II of the paper: (task, method) -> {metric: (mean, std)} under the mixed attack.
PAPER_TABLE2 = {
    ("Reach", "td3_her"): {"success": (0.995, 0.071), "robustness": (0.095, 0.058)},
    ("Reach", "sac_her"): {"success": (0.980, 0.140), "robustness": (0.189, 0.065)},
    ("Reach", "rddpg_her"): {"success": (1.000, 0.000), "robustness": (0.075, 0.029)},
    ("Reach", "rgcrl"): {"success": (1.000, 0.000), "robustness": (0.003, 0.002)},
    ("Push", "td3_her"): {"success": (0.845, 0.362), "robustness": (0.445, 0.132)},
    ("Push", "sac_her"): {"success": (0.535, 0.499), "robustness": (0.750, 0.241)},
    ("Push", "rddpg_her"): {"success": (0.835, 0.371), "robustness": (0.368, 0.167)},
    ("Push", "rgcrl"): {"success": (0.990, 0.100), "robustness": (0.010, 0.005)},
    ("PickAndPlace", "td3_her"): {"success": (0.145, 0.352), "robustness": (0.365, 0.343)},
    ("PickAndPlace", "sac_her"): {"success": (0.220, 0.414), "robustness": (0.526, 0.546)},
    ("PickAndPlace", "rddpg_her"): {"success": (0.215, 0.411), "robustness": (0.425, 0.275)},
    ("PickAndPlace", "rgcrl"): {"success": (0.945, 0.228), "robustness": (0.092, 0.054)},
}



def pooled(values: Sequence[float]) -> tuple[float, float, int]:
    """``(mean, std, n)`` over all values (``ddof=0``), e.g. every episode of every seed."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan, 0
    mean = sum(values) / n
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / n), n


def collect(runs: Iterable[Run], attack: str = "mixed") -> dict:
    """Per ``(task, method)``: seeds, pooled per-episode lists, budget curve, training curves.

    Only runs with an eval JSON (and, for curves, a ``summary.json``) count.
    """
    groups: dict[tuple[str, str], dict] = {}
    for run in runs:
        g = groups.setdefault((run.task, run.method), {
            "seeds": [], "clean": [], "success": [], "robustness": [], "budget": {},
            "curves": {}, "attack_config": None, "by_seed": {}})
        summary = _read_json(run.summary)
        if summary.get("curve"):
            g["curves"][run.seed] = [(row["epoch"], row["eval/success_rate"])
                                     for row in summary["curve"] if "eval/success_rate" in row]
        result = _read_json(run.eval_json(attack))
        if not result:
            continue
        g["seeds"].append(run.seed)
        g["clean"] += result["clean"]["successes"]
        nominal = attacked_at(result, 1.0)
        if nominal is not None:
            g["success"] += nominal["successes"]
            g["robustness"] += nominal["robustness_per_episode"]
            g["attack_config"] = result.get("attack_config")
            g["by_seed"][run.seed] = {
                "clean_success": pooled(result["clean"]["successes"])[0],
                "success": pooled(nominal["successes"])[0],
                "robustness": pooled(nominal["robustness_per_episode"])[0]}
        add_budget(g["budget"], result)
    return groups


def add_budget(budget: dict, result: dict) -> dict:
    """Add one eval JSON's attacked rows to ``budget[scale]`` (episodes pooled, seeds counted):
    the input of :func:`budget_rows`, for the sweep and for ``sota-check/breakdown.py``."""
    for row in result.get("attacked", []):
        b = budget.setdefault(row["scale"], {"success": [], "robustness": [], "seeds": 0})
        b["success"] += row["successes"]
        b["robustness"] += row["robustness_per_episode"]
        b["seeds"] += 1
        b.update({k: row[k] for k in ("delta_m", "delta_a", "eps") if k in row})
    return budget


def table2_rows(groups: dict) -> list[dict]:
    """One row per ``(task, method)``: pooled clean / attacked success, robustness, paper's."""
    rows = []
    for (task, method), g in groups.items():
        clean, success, robust = pooled(g["clean"]), pooled(g["success"]), pooled(g["robustness"])
        paper = PAPER_TABLE2.get((task, method), {})
        p_success = paper.get("success", (math.nan, math.nan))
        p_robust = paper.get("robustness", (math.nan, math.nan))
        cfg = g["attack_config"] or {}
        spread = {}
        for key in ("clean_success", "success", "robustness"):
            means = [g["by_seed"][seed][key] for seed in sorted(g["by_seed"])]
            spread[f"{key}_by_seed"] = " ".join(f"{m:.4g}" for m in means)
            spread[f"{key}_seed_std"] = pooled(means)[1]
        rows.append({
            "task": task, "method": method, "seeds": len(g["seeds"]),
            "seed_list": " ".join(str(s) for s in sorted(g["seeds"])),
            "episodes": success[2],
            "clean_success": clean[0], "clean_success_std": clean[1],
            "success": success[0], "success_std": success[1],
            "robustness": robust[0], "robustness_std": robust[1],
            "paper_success": p_success[0], "paper_success_std": p_success[1],
            "paper_robustness": p_robust[0], "paper_robustness_std": p_robust[1],
            "delta_m": cfg.get("delta_m", math.nan), "delta_a": cfg.get("delta_a", math.nan),
            **spread,
        })
    return rows


def budget_rows(groups: dict) -> list[dict]:
    rows = []
    for (task, method), g in groups.items():
        for scale in sorted(g["budget"]):
            b = g["budget"][scale]
            s, r = pooled(b["success"]), pooled(b["robustness"])
            rows.append({"task": task, "method": method, "scale": scale,
                         "delta_m": b.get("delta_m", math.nan),
                         "delta_a": b.get("delta_a", math.nan), "seeds": b["seeds"],
                         "episodes": s[2], "success": s[0], "success_std": s[1],
                         "robustness": r[0], "robustness_std": r[1]})
    return rows


def curve_rows(groups: dict) -> list[dict]:
    """Fig. 3's points: per ``(task, method, epoch)``, the clean test success pooled over the
    seeds whose curve has that epoch (mean, std, number of seeds)."""
    rows = []
    for (task, method), g in groups.items():
        curves = g["curves"].values()
        for epoch in sorted({e for curve in curves for e, _ in curve}):
            mean, std, n = pooled([v for curve in curves for e, v in curve if e == epoch])
            rows.append({"task": task, "method": method, "epoch": epoch, "seeds": n,
                         "success": mean, "success_std": std})
    return rows


def _pm(mean: float, std: float) -> str:
    return "n/a" if math.isnan(mean) else f"{mean:.3f} ± {std:.3f}"


def _label(method: str) -> str:
    return LABELS.get(method, method)


def format_table2(rows: Sequence[dict], attack: str = "mixed") -> str:
    """Markdown: Table II's layout (measured, paper beside it), then the detail table."""
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {(r["task"], r["method"]): r for r in rows}
    head = "| Task | Metric | " + " | ".join(_label(m) for m in methods) + " |"
    lines = [f"Table II under the `{attack}` attack: measured (pooled mean ± std over seeds x "
             "episodes), paper in brackets.", "", head,
             "|" + " --- |" * (2 + len(methods))]
    for task in tasks:
        for i, (metric, key) in enumerate((("Success Rate", "success"),
                                           ("Robustness", "robustness"))):
            cells = []
            for m in methods:
                r = by.get((task, m))
                if r is None:
                    cells.append("")
                    continue
                cell = _pm(r[key], r[f"{key}_std"])
                if not math.isnan(r[f"paper_{key}"]):
                    cell += f" ({r[f'paper_{key}']:.3f} ± {r[f'paper_{key}_std']:.3f})"
                cells.append(cell)
            lines.append(f"| {task if i == 0 else ''} | {metric} | " + " | ".join(cells) + " |")
    lines += ["", "| task | method | seeds | episodes | clean success | attacked success | "
              "robustness (Eq. 4) | delta_m | delta_a |", "|" + " --- |" * 9]
    for r in rows:
        lines.append(f"| {r['task']} | {_label(r['method'])} | {r['seeds']} ({r['seed_list']}) "
                     f"| {r['episodes']} | {_pm(r['clean_success'], r['clean_success_std'])} | "
                     f"{_pm(r['success'], r['success_std'])} | "
                     f"{_pm(r['robustness'], r['robustness_std'])} | {r['delta_m']:g} | "
                     f"{r['delta_a']:g} |")
    lines += ["", "Spread over seeds: each seed's mean, in seed order (std of those means).", "",
              "| task | method | seeds | clean success | attacked success | robustness (Eq. 4) |",
              "|" + " --- |" * 6]
    old = []  # tasks whose rows come from a report without the per-seed columns
    for r in rows:
        cells = [_by_seed(r, key) for key in ("clean_success", "success", "robustness")]
        lines.append(f"| {r['task']} | {_label(r['method'])} | {r['seed_list']} | "
                     + " | ".join(cells) + " |")
        if "n/a" in cells and r["task"] not in old:
            old.append(r["task"])
    if old:
        lines += ["", f"n/a: the {', '.join(old)} rows come from a report made before the "
                  "per-seed columns; `--only-report` on their runs gives them (from the runs' "
                  "eval JSONs), or `--policies` from the released files."]
    return "\n".join(lines) + "\n"


def _by_seed(row: dict, key: str) -> str:
    """``"0.45 / 0.1 (0.175)"``; "n/a" for a row from a report made before these columns."""
    if f"{key}_by_seed" not in row:
        return "n/a"
    means = str(row[f"{key}_by_seed"]).split()
    return f"{' / '.join(means)} ({row[f'{key}_seed_std']:.3f})"


#: columns :func:`read_csv` keeps as text (``seed_list`` is "0 1 2", not a number)
_TEXT_COLUMNS = {"task", "method", "seed_list", "attack", "clean_success_by_seed",
                 "success_by_seed", "robustness_by_seed"}


def _number(text: str):
    try:
        return int(text)
    except ValueError:
        return float(text)  # "nan" too


def read_csv(path: Path) -> list[dict]:
    """The rows of a ``table2.csv`` / ``budget.csv`` / ``curves.csv`` with their numbers as
    numbers, as :func:`format_table2` and the figures take them."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    try:
        return [{k: v if k in _TEXT_COLUMNS else _number(v) for k, v in r.items() if v != ""}
                for r in rows]
    except ValueError as err:
        raise ValueError(f"{path}: not a sweep report's CSV ({err})") from None


def write_csv(rows: Sequence[dict], path: Path) -> None:
    if not rows:
        path.write_text("")
        return
    # every row's columns, in first-seen order: merged reports of different ages differ
    fields = list(dict.fromkeys(k for r in rows for k in r))
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=fields, restval="")
        writer.writeheader()
        writer.writerows(rows)
