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
   test env of seed ``s`` is seeded ``--eval-seed + s``; the budget is the recipe YAML's
   ``attack`` section as it is now (``--attack-from recipe``, the default) or the
   checkpoint's own (``--attack-from checkpoint``);
3. report: ``table2.md``, ``table2.csv``, ``budget.csv``, ``curves.csv`` and the PNGs in
   ``--report-dir``.
   Means and stds are *pooled over seeds x episodes* (``ddof=0``), which is how Table II's
   stds read: its success stds are exactly ``sqrt(p (1 - p))``.

Runs go to a local pool of ``--workers`` concurrent subprocesses, or with ``--ray ADDRESS``
each train and evaluation is a ``ray.remote`` task of one CPU (:mod:`.execute`).

With ``--policies DIR`` the runs are the released files ``DIR/<task>/<method>_s<seed>.pt``
(``--export``'s layout): evaluated and reported, never trained (no Fig. 3).

A run that stopped half-way (killed, or stopped by SIGINT/SIGTERM) and left a ``state.pt``
is resumed (``resume=true``) rather than retrained. What it does not do: guard against a
second process training the same run at the same time.

The modules, one job each:

* :mod:`.planning`: :class:`Run` (a run and its files), the train and evaluate command lines,
  :class:`EvalSettings`, :func:`is_trained` / :func:`is_evaluated`, :func:`plan` (the
  :class:`Job` s left to do);
* :mod:`.execute`: :func:`run_command`, :func:`execute_local` (a pool of subprocesses),
  :func:`execute_ray` (Ray tasks);
* :mod:`.pool`: :func:`pooled`, :func:`collect`, :func:`table2_rows`, :func:`budget_rows`,
  :func:`curve_rows`, :func:`format_table2` (markdown), :func:`read_csv`, :func:`write_csv`,
  the paper's :data:`PAPER_TABLE2`;
* :mod:`.figures`: :func:`plot_curves` (Fig. 3), :func:`plot_bars` (Fig. 5, 6),
  :func:`plot_budget`;
* :mod:`.report`: :func:`write_report`, the report folder (:func:`draw_report` from its rows);
* :mod:`.merge`: :func:`merge_reports`, one report from the reports of sweeps run apart
  (``--merge DIR,DIR --report-dir OUT``);
* :mod:`.release`: :func:`export_runs`, the released policies of the evaluated runs
  (``--export DIR``);
* :mod:`.portable`: :func:`save_portable`, :func:`restore_portable`, unfinished runs carried
  to another machine without their replay buffers (``--save-portable DIR``,
  ``--restore-portable DIR``);
* :mod:`.records`: :func:`save_records`, :func:`with_records`, finished runs kept as their
  ``summary.json`` and eval JSON, reported but never retrained after their run directories
  are gone (``--records DIR``);
* :mod:`.status`: :func:`sweep_status`, where each run stands and its hours left
  (``--status``);
* :mod:`.cli`: the command line (:func:`build_parser`, :func:`main`); ``__main__`` runs it.
"""
from .cli import METHODS, RESERVED, build_parser, check_overrides, main, parse_seeds
from .execute import execute_local, execute_ray, run_command
from .figures import plot_bars, plot_budget, plot_curves
from .merge import merge_reports
from .planning import (
    DEFAULT_EVAL_SEED,
    RECIPES,
    ROOT,
    EvalSettings,
    Job,
    Run,
    is_evaluated,
    is_trained,
    plan,
    recipe_attack_section,
    recipe_path,
)
from .pool import (
    LABELS,
    PAPER_TABLE2,
    budget_rows,
    collect,
    curve_rows,
    format_table2,
    pooled,
    read_csv,
    table2_rows,
    write_csv,
)
from .report import draw_report, write_report

__all__ = [
    "DEFAULT_EVAL_SEED",
    "LABELS",
    "METHODS",
    "PAPER_TABLE2",
    "RECIPES",
    "RESERVED",
    "ROOT",
    "EvalSettings",
    "Job",
    "Run",
    "budget_rows",
    "build_parser",
    "check_overrides",
    "collect",
    "curve_rows",
    "draw_report",
    "execute_local",
    "execute_ray",
    "format_table2",
    "is_evaluated",
    "is_trained",
    "main",
    "merge_reports",
    "parse_seeds",
    "plan",
    "plot_bars",
    "plot_budget",
    "plot_curves",
    "pooled",
    "read_csv",
    "recipe_attack_section",
    "recipe_path",
    "run_command",
    "table2_rows",
    "write_csv",
    "write_report",
]
