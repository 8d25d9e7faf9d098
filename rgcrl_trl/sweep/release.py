"""The sweep's exports (``--export DIR``): every run that is trained and evaluated with the
sweep's settings becomes ``DIR/<task>/<method>_s<seed>.pt`` (:func:`rgcrl_trl.export.export_policy`:
actor, normaliser, config, the commit its checkpoint recorded, env steps, the Table II
figures of its evaluation), and ``DIR/README.md`` is rewritten to list them. A file newer
than both its run's checkpoint and evaluation is left as it is.
"""
from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path

from .planning import EvalSettings, Run, is_evaluated, is_trained


def release_path(run: Run, models_dir) -> Path:
    return Path(models_dir) / run.task / f"{run.method}_s{run.seed}.pt"


def export_runs(runs: Iterable[Run], settings: EvalSettings, models_dir) -> list[str]:
    """Export what is finished; returns one note per run exported or left out (and why)."""
    from rgcrl_trl.export import export_policy, write_index

    notes, released = [], False
    for run in runs:
        if run.record:
            notes.append(f"{run.name}: a record (no checkpoint here), not exported; its "
                         f"release, if any, is {release_path(run, models_dir)}")
            continue
        if not (is_trained(run) and is_evaluated(run, settings)):
            continue  # the plan's notes already say what is missing
        dst = release_path(run, models_dir)
        source = max(run.checkpoint.stat().st_mtime, run.eval_json(settings.attack).stat().st_mtime)
        if dst.is_file() and dst.stat().st_mtime >= source:
            notes.append(f"{run.name}: {dst} is up to date")
            released = True
            continue
        evaluation = json.loads(run.eval_json(settings.attack).read_text())
        meta = export_policy(run.checkpoint, dst, evaluation=evaluation)
        notes.append(f"{run.name}: exported to {dst} (commit {meta['commit']}, "
                     f"{meta['env_steps']} env steps)")
        released = True
    if released:
        write_index(models_dir)
    return notes
