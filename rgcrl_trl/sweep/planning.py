"""Planning: the runs of a sweep, their command lines, and what is left to do.

A :class:`Run` is one ``<out>/<method>_<task>_s<seed>`` and knows where its files live.

1. train: ``python recipes/<method>.py env.task=... env.seed=... logger.out_dir=<out> ...``
   (:func:`_train_command`, the one place that says how a run is trained); skipped when the
   run's ``summary.json`` exists (:func:`is_trained`, i.e. it finished). A run that stopped
   half-way (killed, or stopped by SIGINT/SIGTERM) and left a ``state.pt`` is resumed
   (``resume=true``) rather than retrained;
2. evaluate: ``python -m rgcrl_trl.evaluate <run>/checkpoint.pt --attack mixed ...`` writing
   ``<run>/eval_<attack>.json`` (:func:`_eval_command`); skipped when that file exists with the
   same :class:`EvalSettings` (:func:`is_evaluated`). The test env of seed ``s`` is seeded
   ``--eval-seed + s``; the budget is the recipe YAML's ``attack`` section (default) or the
   checkpoint's own (falling back to the recipe's for checkpoints saved without one).

:func:`plan` turns runs into :class:`Job` s, the steps still to run. It runs nothing
(:mod:`.execute` does). What it does not do: guard against a second process training the same
run at the same time.
"""
from __future__ import annotations

import json
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

from rgcrl_trl.run_files import STATE_FILE

ROOT = Path(__file__).resolve().parents[2]  # the checkout: rgcrl_trl/sweep/planning.py
RECIPES = ROOT / "recipes"
DEFAULT_EVAL_SEED = 123_456


@dataclass(frozen=True)
class Run:
    """One training run of the sweep and where its files live."""

    method: str
    task: str
    seed: int
    out: Path
    #: a finished run kept as a record (``summary.json`` and eval JSON, no checkpoint) in the
    #: records folder ``out`` (:mod:`.records`): reported, never trained or evaluated
    record: bool = False
    #: a released policy file (``--policies``, :func:`.release.release_path`) evaluated in
    #: place of the run's checkpoint: never trained; its eval JSON goes to ``dir`` as usual
    policy: Path | None = None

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
        return Path(self.policy) if self.policy is not None else self.dir / "checkpoint.pt"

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
    # a killed or stopped run continues from its state.pt (rgcrl_trl.resume)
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
        from rgcrl_trl.attacks.config import complete_section
        same_attack = (self.attack_from != "recipe" or not self.scales()
                       or (isinstance(result.get("attack_config"), dict)
                           # a field added since, at the value the old code used, is the same
                           and complete_section(result["attack_config"])
                           == complete_section(recipe_attack_section(run.method))))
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
    """A run is finished when the recipe wrote its ``summary.json`` (after the checkpoint);
    a released policy (``run.policy``) when its file is there."""
    if run.policy is not None:
        return run.checkpoint.is_file()
    return run.summary.is_file() and run.checkpoint.is_file()


def is_evaluated(run: Run, settings: EvalSettings) -> bool:
    return settings.matches(_read_json(run.eval_json(settings.attack)), run)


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
        if run.record:
            notes.append(f"{run.name}: finished and evaluated (record in {run.out}), skipped")
            continue
        steps = []
        trained = is_trained(run)
        if run.policy is not None and not trained:
            notes.append(f"{run.name}: no released policy {run.checkpoint}, skipped")
            continue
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
