"""Sweep runner: methods x tasks x seeds -> train -> evaluate -> Table II and Fig. 3, 5, 6.

The paper trains every method with 5 seeds per task, tests each final model for 100 episodes
under the mixed attack (Fig. 4) and reports, per method and task, the success rate and the
robustness (Eq. 4) as mean +- std (Table II), the training curves (Fig. 3, mean +- std over
seeds) and bar charts of both test metrics (Fig. 5, Fig. 6). One command reproduces all of
it::

    python -m rgcrl_trl.sweep --methods td3_her,sac_her,rddpg_her,rgcrl --tasks Reach \\
        --seeds 0,1,2,3,4 --out runs/sweep --report-dir docs/table2

Per run ``<out>/<method>_<task>_s<seed>``:

1. train: ``python recipes/<method>.py env.task=... env.seed=... logger.out_dir=<out> ...``
   (a subprocess; skipped when the run's ``summary.json`` exists, i.e. it finished);
2. evaluate: ``python -m rgcrl_trl.evaluate <run>/checkpoint.pt --attack mixed ...`` writing
   ``<run>/eval_<attack>.json`` (skipped when that file exists with the same settings). The
   test env of seed ``s`` is seeded ``--eval-seed + s``; the budget is the checkpoint's own
   ``attack`` section (or the recipe YAML's, for checkpoints saved without one);
3. report: ``table2.md``, ``table2.csv``, ``budget.csv`` and the PNGs in ``--report-dir``.
   Means and stds are *pooled over seeds x episodes* (``ddof=0``), which is how Table II's
   stds read: its success stds are exactly ``sqrt(p (1 - p))``.

Runs go to a local pool of ``--workers`` concurrent subprocesses (one run's train and
evaluation stay in order), or with ``--ray ADDRESS`` (``local`` starts a Ray on this
machine) each train and evaluation is a ``ray.remote`` task of one CPU; Ray is the optional
extra ``pip install -e .[ray]``. On a cluster, ``--out`` must be on a file system every node
sees, and every node needs this checkout at the same path.

A run that stopped half-way (killed, or stopped by SIGINT/SIGTERM) and left a ``state.pt``
is resumed (``resume=true``) rather than retrained. What it does not do: guard against a
second process training the same run at the same time.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import os
import subprocess
import sys
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from rgcrl_trl.checkpointing import STATE_FILE

ROOT = Path(__file__).resolve().parents[1]
RECIPES = ROOT / "recipes"
METHODS = ("td3_her", "sac_her", "rddpg_her", "rgcrl")
LABELS = {"td3_her": "TD3-HER", "sac_her": "SAC-HER", "rddpg_her": "RDDPG-HER", "rgcrl": "RGCRL"}
#: keys that the sweep sets itself; an override of one of them is refused.
RESERVED = ("env.task", "env.seed", "logger.out_dir", "logger.exp_name")
DEFAULT_EVAL_SEED = 123_456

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


# ---------------------------------------------------------------------------- runs and commands
@dataclass(frozen=True)
class Run:
    """One training run of the sweep and where its files live."""

    method: str
    task: str
    seed: int
    out: Path

    @property
    def name(self) -> str:
        return f"{self.method}_{self.task}_s{self.seed}"

    @property
    def dir(self) -> Path:
        return Path(self.out) / self.name

    @property
    def summary(self) -> Path:
        return self.dir / "summary.json"

    @property
    def checkpoint(self) -> Path:
        return self.dir / "checkpoint.pt"

    def eval_json(self, attack: str) -> Path:
        return self.dir / f"eval_{attack}.json"

    def log(self, step: str) -> Path:
        return Path(self.out) / f"{self.name}.{step}.log"


def recipe_path(method: str) -> Path:
    """``recipes/<method>.py``; raises ValueError listing the recipes there are."""
    path = RECIPES / f"{method}.py"
    if not path.is_file():
        known = sorted(p.stem for p in RECIPES.glob("*.py")) if RECIPES.is_dir() else []
        raise ValueError(f"unknown method {method!r}; valid methods are {known}")
    return path


def _train_command(method: str, task: str, seed: int, out, overrides: Sequence[str] = ()
                   ) -> list[str]:
    """The recipe command line that trains one run (``<out>/<method>_<task>_s<seed>``).

    The one place that says how a run is trained; ``overrides`` (``key=value``) come last.
    """
    run = Run(method, task, seed, Path(out))
    # a killed or stopped run continues from its state.pt (rgcrl_trl.checkpointing)
    resume = ["resume=true"] if (run.dir / STATE_FILE).is_file() else []
    return [sys.executable, str(recipe_path(method)), f"env.task={task}", f"env.seed={seed}",
            f"logger.out_dir={Path(out).resolve()}", f"logger.exp_name={run.name}",
            "logger.progress_bar=false", "threads=1", *resume, *overrides]


@dataclass(frozen=True)
class EvalSettings:
    """What an evaluation of the sweep asks for; an eval JSON with other settings is redone."""

    attack: str = "mixed"
    episodes: int = 100
    budget_scales: tuple[float, ...] = (0.0, 0.5, 1.0, 2.0)
    budget_episodes: int | None = None
    eval_seed: int = DEFAULT_EVAL_SEED
    #: "recipe": every model is tested under the ``attack`` section of its recipe's config as
    #: it is now (one Table II attack for all, and an eval made under an older default is
    #: redone); "checkpoint": under the section saved in the checkpoint.
    attack_from: str = "recipe"

    def seed(self, run: Run) -> int:
        return self.eval_seed + run.seed

    def matches(self, result: dict, run: Run) -> bool:
        """True if ``result`` (an eval JSON) was made with these settings for ``run``."""
        same_attack = (self.attack_from != "recipe" or not self.scales()
                       or result.get("attack_config") == recipe_attack_section(run.method))
        return (result.get("attack") == self.attack
                and result.get("episodes") == self.episodes
                and result.get("budget_episodes") == (self.budget_episodes or self.episodes)
                and result.get("seed") == self.seed(run)
                and sorted(r["scale"] for r in result.get("attacked", []))
                == sorted(self.scales())
                and same_attack)

    def scales(self) -> list[float]:
        """The attacked scales (none for a clean-only evaluation)."""
        return [] if self.attack in ("none", "clean") else list(self.budget_scales)


def recipe_attack_section(method: str) -> dict:
    """The ``attack`` section of ``recipes/config_<method>.yaml`` as it is now, a plain dict."""
    from omegaconf import OmegaConf

    from rgcrl_trl.config import load_config

    section = load_config(RECIPES / f"config_{method}.yaml", []).attack
    return OmegaConf.to_container(section, resolve=True)


def _eval_command(run: Run, settings: EvalSettings) -> list[str]:
    """The ``rgcrl_trl.evaluate`` command line that writes ``run``'s eval JSON."""
    cmd = [sys.executable, "-m", "rgcrl_trl.evaluate", str(run.checkpoint.resolve()),
           "--attack", settings.attack, "--episodes", str(settings.episodes),
           "--seed", str(settings.seed(run)), "--threads", "1",
           "--json", str(run.eval_json(settings.attack).resolve())]
    if settings.scales():
        cmd += ["--budget-scales", ",".join(f"{s:g}" for s in settings.budget_scales)]
    if settings.budget_episodes:
        cmd += ["--budget-episodes", str(settings.budget_episodes)]
    summary = _read_json(run.summary)
    if settings.scales() and (settings.attack_from == "recipe" or (
            summary and "attack" not in summary.get("config", {}))):
        # the recipe's current attack (or: a checkpoint saved before the recipes had an
        # `attack` section)
        cmd += ["--attack-config", str(RECIPES / f"config_{run.method}.yaml")]
    return cmd


def _read_json(path: Path) -> dict:
    try:
        return json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return {}


def is_trained(run: Run) -> bool:
    """A run is finished when the recipe wrote its ``summary.json`` (after the checkpoint)."""
    return run.summary.is_file() and run.checkpoint.is_file()


def is_evaluated(run: Run, settings: EvalSettings) -> bool:
    return settings.matches(_read_json(run.eval_json(settings.attack)), run)


# ---------------------------------------------------------------------------- execution
def run_command(cmd: Sequence[str], log: str, after: int = 0) -> int:
    """Run ``cmd`` (stdout and stderr appended to ``log``) unless the step ``after`` failed.

    Returns the exit status (``after`` itself when it is non-zero). A top-level function, so
    a Ray worker can run it; ``after`` is the previous step's status (a Ray object ref there).
    """
    if after != 0:
        return after
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
           "WANDB_MODE": os.environ.get("WANDB_MODE", "offline")}
    with open(log, "a") as fh:
        fh.write("$ " + " ".join(cmd) + "\n")
        fh.flush()
        return subprocess.run(list(cmd), stdout=fh, stderr=subprocess.STDOUT, cwd=str(ROOT),
                              env=env).returncode


@dataclass
class Job:
    """The steps still to run for one run: ``[(step, command, log), ...]`` in order."""

    run: Run
    steps: list[tuple[str, list[str], str]]


def plan(runs: Iterable[Run], settings: EvalSettings, overrides: Sequence[str] = (), *,
         train: bool = True, evaluate: bool = True) -> tuple[list[Job], list[str]]:
    """The jobs left to do, and one line per run saying what is skipped and why."""
    jobs, notes = [], []
    for run in runs:
        steps = []
        trained = is_trained(run)
        if not trained and train:
            if (run.dir / STATE_FILE).is_file():
                notes.append(f"{run.name}: unfinished, resuming from its {STATE_FILE}")
            elif run.dir.is_dir():
                notes.append(f"{run.name}: unfinished (no summary.json), training from scratch")
            steps.append(("train", _train_command(run.method, run.task, run.seed, run.out,
                                                  overrides), str(run.log("train"))))
        elif not trained:
            notes.append(f"{run.name}: not trained (no summary.json), not training")
            continue
        if evaluate and (not trained or not is_evaluated(run, settings)):
            # the command is built after training when the summary exists
            steps.append(("eval", None, str(run.log("eval"))))
        if not steps:
            notes.append(f"{run.name}: finished and evaluated, skipped")
        else:
            jobs.append(Job(run, steps))
    return jobs, notes


def _resolve(job: Job, settings: EvalSettings) -> Callable[[str, list[str] | None], list[str]]:
    """``command(step, cmd)``: the evaluation's command line is built when it is due."""
    def command(step: str, cmd):
        return _eval_command(job.run, settings) if step == "eval" else cmd
    return command


def execute_local(jobs: Sequence[Job], settings: EvalSettings, *, workers: int = 1,
                  runner: Callable[[Sequence[str], str], int] | None = None) -> dict[str, int]:
    """Run the jobs on a pool of ``workers`` threads, each driving its run's subprocesses in
    order; returns ``{"<run>.<step>": exit status}`` (-1: not run, the previous step failed).
    ``runner(cmd, log)`` runs one command (default :func:`run_command`)."""
    runner = runner or run_command
    def one(job: Job) -> dict[str, int]:
        status, command = {}, _resolve(job, settings)
        for step, cmd, log in job.steps:
            key = f"{job.run.name}.{step}"
            if any(v != 0 for v in status.values()):
                status[key] = -1
                continue
            print(f"[sweep] {key}: start (log {log})", flush=True)
            status[key] = runner(command(step, cmd), log)
            print(f"[sweep] {key}: exit {status[key]}", flush=True)
        return status

    out: dict[str, int] = {}
    if workers <= 1:
        for job in jobs:
            out.update(one(job))
        return out
    with ThreadPoolExecutor(max_workers=workers) as pool:
        for status in pool.map(one, jobs):
            out.update(status)
    return out


def _import_ray():
    try:
        import ray
    except ImportError:
        raise ImportError("--ray needs Ray: pip install -e '.[ray]' (or ray==2.60.0)") from None
    return ray


def execute_ray(jobs: Sequence[Job], settings: EvalSettings, address: str, *,
                workers: int | None = None) -> dict[str, int]:
    """Run every train and evaluation as a ``ray.remote`` task (``num_cpus=1``).

    ``address="local"`` starts Ray on this machine (with ``workers`` CPUs if given); any
    other value is passed to ``ray.init(address=...)`` (``auto``, ``ray://host:10001``).
    A run's evaluation waits for its training: the training's result ref is its argument.
    Evaluation commands are built when the jobs are submitted, so the ``--attack-config``
    fallback of a checkpoint saved without an ``attack`` section applies only to runs
    already trained at that time (new runs always have one).
    """
    ray = _import_ray()
    if address == "local":
        ray.init(**({"num_cpus": workers} if workers else {}))
    else:
        ray.init(address=address)
    try:
        remote = ray.remote(num_cpus=1)(run_command)
        refs: dict[str, object] = {}
        for job in jobs:
            previous, command = 0, _resolve(job, settings)
            for step, cmd, log in job.steps:
                previous = remote.remote(command(step, cmd), log, previous)
                refs[f"{job.run.name}.{step}"] = previous
        values = ray.get(list(refs.values()))
    finally:
        ray.shutdown()  # stops a local Ray; on a cluster it only disconnects
    return dict(zip(refs, (int(v) for v in values)))


# ---------------------------------------------------------------------------- aggregation
def pooled(values: Sequence[float]) -> tuple[float, float, int]:
    """``(mean, std, n)`` over all values (``ddof=0``), e.g. every episode of every seed."""
    n = len(values)
    if n == 0:
        return math.nan, math.nan, 0
    mean = sum(values) / n
    return mean, math.sqrt(sum((v - mean) ** 2 for v in values) / n), n


def _attacked_at(result: dict, scale: float) -> dict | None:
    return next((r for r in result.get("attacked", []) if r["scale"] == scale), None)


def collect(runs: Iterable[Run], attack: str = "mixed") -> dict:
    """Per ``(task, method)``: seeds, pooled per-episode lists, budget curve, training curves.

    Only runs with an eval JSON (and, for curves, a ``summary.json``) count.
    """
    groups: dict[tuple[str, str], dict] = {}
    for run in runs:
        g = groups.setdefault((run.task, run.method), {
            "seeds": [], "clean": [], "success": [], "robustness": [], "budget": {},
            "curves": {}, "attack_config": None})
        summary = _read_json(run.summary)
        if summary.get("curve"):
            g["curves"][run.seed] = [(row["epoch"], row["eval/success_rate"])
                                     for row in summary["curve"] if "eval/success_rate" in row]
        result = _read_json(run.eval_json(attack))
        if not result:
            continue
        g["seeds"].append(run.seed)
        g["clean"] += result["clean"]["successes"]
        nominal = _attacked_at(result, 1.0)
        if nominal is not None:
            g["success"] += nominal["successes"]
            g["robustness"] += nominal["robustness_per_episode"]
            g["attack_config"] = result.get("attack_config")
        for row in result.get("attacked", []):
            b = g["budget"].setdefault(row["scale"], {"success": [], "robustness": [],
                                                      "seeds": 0})
            b["success"] += row["successes"]
            b["robustness"] += row["robustness_per_episode"]
            b["seeds"] += 1
            b.update({k: row[k] for k in ("delta_m", "delta_a", "eps") if k in row})
    return groups


def table2_rows(groups: dict) -> list[dict]:
    """One row per ``(task, method)``: pooled clean / attacked success, robustness, paper's."""
    rows = []
    for (task, method), g in groups.items():
        clean, success, robust = pooled(g["clean"]), pooled(g["success"]), pooled(g["robustness"])
        paper = PAPER_TABLE2.get((task, method), {})
        p_success = paper.get("success", (math.nan, math.nan))
        p_robust = paper.get("robustness", (math.nan, math.nan))
        cfg = g["attack_config"] or {}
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


def _pm(mean: float, std: float) -> str:
    return "n/a" if math.isnan(mean) else f"{mean:.3f} ± {std:.3f}"


def _label(method: str) -> str:
    return LABELS.get(method, method)


def _seeds(n: int) -> str:
    return f"{n} seed" if n == 1 else f"{n} seeds"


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
    return "\n".join(lines) + "\n"


def write_csv(rows: Sequence[dict], path: Path) -> None:
    if not rows:
        path.write_text("")
        return
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


# ---------------------------------------------------------------------------- figures
def _pyplot():
    try:
        import matplotlib
    except ImportError:
        raise ImportError("the sweep's figures need matplotlib: pip install -e '.[report]'"
                          ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_curves(groups: dict, path: Path) -> None:
    """Fig. 3: clean test success vs epoch, mean ± std over seeds, one panel per task."""
    plt = _pyplot()
    tasks = list(dict.fromkeys(t for t, _ in groups))
    fig, axes = plt.subplots(1, len(tasks), figsize=(4.5 * len(tasks), 3.5), squeeze=False)
    for ax, task in zip(axes[0], tasks):
        for (t, method), g in groups.items():
            if t != task or not g["curves"]:
                continue
            epochs = sorted({e for curve in g["curves"].values() for e, _ in curve})
            mean, std = [], []
            for e in epochs:
                vals = [v for curve in g["curves"].values() for ep, v in curve if ep == e]
                m, s, _ = pooled(vals)
                mean.append(m)
                std.append(s)
            line, = ax.plot(epochs, mean, label=f"{_label(method)} ({_seeds(len(g['curves']))})")
            ax.fill_between(epochs, [m - s for m, s in zip(mean, std)],
                            [m + s for m, s in zip(mean, std)], color=line.get_color(), alpha=0.2)
        ax.set(title=task, xlabel="epoch", ylabel="success rate (clean test)", ylim=(-0.05, 1.05))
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
        ax.bar(xs, vals, width, yerr=errs, capsize=3, label=_label(m))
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


def plot_budget(rows: Sequence[dict], path: Path) -> None:
    """Success (top) and robustness (bottom) against the budget multiple, per task."""
    plt = _pyplot()
    tasks = list(dict.fromkeys(r["task"] for r in rows))
    fig, axes = plt.subplots(2, len(tasks), figsize=(4.5 * len(tasks), 6), squeeze=False)
    for col, task in enumerate(tasks):
        for method in dict.fromkeys(r["method"] for r in rows if r["task"] == task):
            pts = sorted((r for r in rows if r["task"] == task and r["method"] == method),
                         key=lambda r: r["scale"])
            xs = [r["scale"] for r in pts]
            for row, key in enumerate(("success", "robustness")):
                axes[row][col].errorbar(xs, [r[key] for r in pts],
                                        yerr=[r[f"{key}_std"] for r in pts], marker="o",
                                        capsize=3, label=_label(method))
        axes[0][col].set(title=task, ylabel="success rate (attacked)", ylim=(-0.05, 1.1))
        axes[1][col].set(xlabel="budget multiple (x delta_m, delta_a)",
                         ylabel="robustness, Eq. 4 (lower is better)")
        axes[0][col].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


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


# ---------------------------------------------------------------------------- command line
def _csv_list(text: str, what: str) -> list[str]:
    items = [x.strip() for x in str(text).split(",") if x.strip()]
    if not items:
        raise ValueError(f"--{what} is empty")
    if len(set(items)) != len(items):
        raise ValueError(f"--{what} names an entry twice: {text!r}")
    return items


def parse_seeds(text: str) -> list[int]:
    seeds = []
    for item in _csv_list(text, "seeds"):
        try:
            seeds.append(int(item))
        except ValueError:
            raise ValueError(f"seed {item!r} is not an integer") from None
    return seeds


def check_overrides(overrides: Sequence[str]) -> list[str]:
    """Recipe overrides must read ``key=value`` and leave the sweep's own keys alone."""
    for item in overrides:
        if "=" not in item or item.startswith("="):
            raise ValueError(f"recipe override {item!r} is not of the form key=value")
        key = item.split("=", 1)[0]
        if key in RESERVED:
            raise ValueError(f"recipe override {item!r} sets {key!r}, which the sweep sets "
                             f"for each run ({', '.join(RESERVED)})")
    return list(overrides)


def build_parser() -> argparse.ArgumentParser:
    from rgcrl_trl.evaluate import attack_names

    p = argparse.ArgumentParser(prog="python -m rgcrl_trl.sweep",
                                description=__doc__.split("\n")[0])
    p.add_argument("--methods", default=",".join(METHODS), help="comma-separated recipes")
    p.add_argument("--tasks", default="Reach", help="comma-separated tasks (Reach,Push,...)")
    p.add_argument("--seeds", default="0,1,2,3,4", help="comma-separated training seeds")
    p.add_argument("--out", default="runs/sweep", help="folder of the run directories")
    p.add_argument("--attack", default="mixed", help=f"test attack, one of {attack_names()}")
    p.add_argument("--episodes", type=int, default=100, help="test episodes per model")
    p.add_argument("--budget-scales", default="0,0.5,1,2",
                   help="multiples of the budget tested (1 is always added: Table II)")
    p.add_argument("--budget-episodes", type=int, default=None,
                   help="test episodes at the scales other than 1 (default: --episodes)")
    p.add_argument("--attack-from", choices=("recipe", "checkpoint"), default="recipe",
                   help="test under the recipe's current `attack` section (default: one Table "
                        "II attack for every model) or under the checkpoint's own")
    p.add_argument("--eval-seed", type=int, default=DEFAULT_EVAL_SEED,
                   help="the test env of training seed s is seeded eval-seed + s")
    p.add_argument("--workers", type=int, default=1, help="concurrent runs (local or Ray)")
    p.add_argument("--ray", default=None, metavar="ADDRESS",
                   help="run the steps as Ray tasks: a cluster address, or 'local'")
    p.add_argument("--report-dir", default=None, help="default: <out>/report")
    stage = p.add_mutually_exclusive_group()
    stage.add_argument("--no-train", action="store_true",
                       help="evaluate finished runs only, never train")
    stage.add_argument("--only-report", action="store_true",
                       help="neither train nor evaluate: report what is there")
    p.add_argument("overrides", nargs="*", help="recipe overrides key=value, for every run")
    return p


def main(argv=None) -> int:
    from rgcrl_trl.envs import TASKS, resolve_task
    from rgcrl_trl.evaluate import attack_names, parse_scales

    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        methods = _csv_list(args.methods, "methods")
        for m in methods:
            recipe_path(m)
        tasks = _csv_list(args.tasks, "tasks")
        for t in tasks:
            if t not in TASKS:
                resolve_task(t)  # a panda-gym id is fine too; an unknown name raises
        seeds = parse_seeds(args.seeds)
        scales = parse_scales(args.budget_scales)
        if 1.0 not in scales:
            scales.append(1.0)
        overrides = check_overrides(args.overrides)
        if args.attack not in attack_names():
            raise ValueError(f"unknown attack {args.attack!r}; valid attacks are "
                             f"{attack_names()}")
        for flag, n in (("--episodes", args.episodes), ("--budget-episodes",
                                                        args.budget_episodes),
                        ("--workers", args.workers)):
            if n is not None and n <= 0:
                raise ValueError(f"{flag} must be a positive integer, got {n}")
    except ValueError as err:
        parser.error(str(err))

    out = Path(args.out)
    runs = [Run(m, t, s, out) for t in tasks for m in methods for s in seeds]
    settings = EvalSettings(args.attack, args.episodes, tuple(sorted(scales)),
                            args.budget_episodes, args.eval_seed, args.attack_from)
    status: dict[str, int] = {}
    if not args.only_report:
        jobs, notes = plan(runs, settings, overrides, train=not args.no_train)
        for note in notes:
            print(f"[sweep] {note}", flush=True)
        n_train = sum(step == "train" for job in jobs for step, _, _ in job.steps)
        n_eval = sum(step == "eval" for job in jobs for step, _, _ in job.steps)
        print(f"[sweep] {len(runs)} runs: {n_train} to train, {n_eval} to evaluate", flush=True)
        if args.ray and jobs:
            status = execute_ray(jobs, settings, args.ray, workers=args.workers)
        elif jobs:
            status = execute_local(jobs, settings, workers=args.workers)
    report_dir = Path(args.report_dir) if args.report_dir else out / "report"
    paths = write_report(runs, report_dir, args.attack)
    print(paths["table2.md"].read_text())
    print(f"[sweep] report: {', '.join(str(p) for p in paths.values())}", flush=True)
    failed = {k: v for k, v in status.items() if v != 0}
    if failed:
        print(f"[sweep] failed steps (see their logs): {failed}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
