"""The command line ``python -m rgcrl_trl.sweep``: check the arguments, plan, execute,
report (see the package's docstring and ``docs/evaluation.md``)."""
from __future__ import annotations

import argparse
import dataclasses
import sys
from collections.abc import Sequence
from pathlib import Path

from rgcrl_trl.resume import STOPPED

from .execute import execute_local, execute_ray
from .merge import merge_reports
from .planning import DEFAULT_EVAL_SEED, EvalSettings, Run, plan, recipe_path
from .portable import restore_portable, save_portable
from .records import save_records, with_records
from .release import export_runs, release_path
from .report import write_report
from .status import format_status, sweep_status

#: the package docstring's first line
DESCRIPTION = ("Sweep runner: methods x tasks x seeds -> train -> evaluate -> Table II and "
               "Fig. 3, 5, 6.")

METHODS = ("td3_her", "sac_her", "rddpg_her", "rgcrl")
#: keys that the sweep sets itself; an override of one of them is refused.
RESERVED = ("env.task", "env.seed", "logger.out_dir", "logger.exp_name")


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


def _check_policies(args: argparse.Namespace, overrides: Sequence[str]) -> None:
    """``--policies`` evaluates files and trains nothing: what only a training run has is
    refused, naming the flag."""
    if not Path(args.policies).is_dir():
        raise ValueError(f"--policies {args.policies!r} is not a folder (of "
                         "<task>/<method>_s<seed>.pt files, e.g. models)")
    for flag, given in (("--export", args.export), ("--records", args.records),
                        ("--status", args.status), ("--merge", args.merge),
                        ("--save-portable", args.save_portable),
                        ("--restore-portable", args.restore_portable)):
        if given:
            raise ValueError(f"--policies evaluates released files, which have no training "
                             f"run: {flag} does not apply")
    if overrides:
        raise ValueError(f"--policies trains nothing: the recipe overrides {list(overrides)} "
                         "would not be used")


def build_parser() -> argparse.ArgumentParser:
    from rgcrl_trl.evaluate import attack_names

    p = argparse.ArgumentParser(prog="python -m rgcrl_trl.sweep", description=DESCRIPTION)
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
    p.add_argument("--export", default=None, metavar="DIR",
                   help="also release every evaluated run as DIR/<task>/<method>_s<seed>.pt "
                        "and rewrite DIR/README.md (e.g. models)")
    p.add_argument("--records", default=None, metavar="DIR",
                   help="keep every finished, evaluated run's summary.json and eval JSON in "
                        "DIR/<run>/ (small enough to commit), and take a run not finished in "
                        "--out from its record there: reported, not trained again")
    p.add_argument("--policies", default=None, metavar="DIR",
                   help="evaluate the released policies DIR/<task>/<method>_s<seed>.pt (e.g. "
                        "models) instead of trained runs, into --out/<run>/, and report them: "
                        "Table II from the released files, without training (no Fig. 3: the "
                        "files hold no learning curve)")
    stage = p.add_mutually_exclusive_group()
    stage.add_argument("--no-train", action="store_true",
                       help="evaluate finished runs only, never train")
    stage.add_argument("--only-report", action="store_true",
                       help="neither train nor evaluate: report what is there")
    stage.add_argument("--status", action="store_true",
                       help="only print where each run stands: state, env steps, hours left")
    stage.add_argument("--merge", default=None, metavar="DIR,DIR",
                       help="only combine the report folders of sweeps run apart (different "
                            "tasks or methods) into --report-dir")
    stage.add_argument("--save-portable", default=None, metavar="DIR",
                       help="only write DIR/<run>.pt for every unfinished run with a state.pt: "
                            "the state less its replay buffer, small enough to commit")
    stage.add_argument("--restore-portable", default=None, metavar="DIR",
                       help="only put DIR/<run>.pt back as the state.pt of each run that has "
                            "none (on a new machine); the sweep then resumes it from an empty "
                            "replay buffer")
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
        if args.policies is not None:
            _check_policies(args, overrides)
        if args.merge is not None:
            if not args.report_dir:
                raise ValueError("--merge needs --report-dir, the folder of the combined report")
            paths = merge_reports(_csv_list(args.merge, "merge"), args.report_dir, args.attack)
    except ValueError as err:
        parser.error(str(err))
    if args.merge is not None:
        print(paths["table2.md"].read_text())
        print(f"[sweep] merged report: {', '.join(str(p) for p in paths.values())}", flush=True)
        return 0

    out = Path(args.out)
    runs = [Run(m, t, s, out) for t in tasks for m in methods for s in seeds]
    if args.policies is not None:
        runs = [dataclasses.replace(r, policy=release_path(r, args.policies)) for r in runs]
    settings = EvalSettings(args.attack, args.episodes, tuple(sorted(scales)),
                            args.budget_episodes, args.eval_seed, args.attack_from)
    if args.save_portable or args.restore_portable:
        try:
            notes = (save_portable(runs, args.save_portable) if args.save_portable
                     else restore_portable(runs, args.restore_portable))
        except ValueError as err:   # a file that is not a state.pt: named, no traceback
            parser.error(str(err))
        for note in notes or ["no run of the grid to carry"]:
            print(f"[sweep] {note}", flush=True)
        return 0
    if args.records:
        runs, notes = with_records(runs, settings, args.records)
        for note in notes:
            print(f"[sweep] {note}", flush=True)
    if args.status:
        print(format_status(sweep_status(runs, settings, overrides)), end="")
        return 0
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
            keep = None
            if args.records:   # each run's record as soon as it is evaluated
                def keep(run: Run) -> None:
                    for note in save_records([run], settings, args.records):
                        print(f"[sweep] {note}", flush=True)
            status = execute_local(jobs, settings, workers=args.workers, on_done=keep)
    if args.records:  # before the report: a run finished just now is kept at once
        for note in save_records(runs, settings, args.records):
            print(f"[sweep] {note}", flush=True)
    report_dir = Path(args.report_dir) if args.report_dir else out / "report"
    paths = write_report(runs, report_dir, args.attack)
    print(paths["table2.md"].read_text())
    print(f"[sweep] report: {', '.join(str(p) for p in paths.values())}", flush=True)
    if args.export:
        for note in export_runs(runs, settings, args.export):
            print(f"[sweep] {note}", flush=True)
    # a training stopped by SIGINT / SIGTERM exits STOPPED (rgcrl_trl.pipeline.cli) with its
    # state.pt written: not a failure; its evaluation (-1, not run) waits for the resume
    stopped = sorted(k.removesuffix(".train") for k, v in status.items()
                     if k.endswith(".train") and v == STOPPED)
    waiting = {f"{name}.eval" for name in stopped}
    failed = {k: v for k, v in status.items()
              if v != 0 and not (v == STOPPED and k.endswith(".train")) and k not in waiting}
    if stopped:
        print(f"[sweep] stopped by a signal, resumable with the same command (state.pt "
              f"written): {', '.join(stopped)}", flush=True)
    if failed:
        print(f"[sweep] failed steps (see their logs): {failed}", file=sys.stderr)
        return 1
    return STOPPED if stopped else 0
