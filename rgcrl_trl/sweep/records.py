"""Finished runs kept without their checkpoints (``--records DIR``).

A run's Table II data, its ``summary.json`` (config, curve) and its ``eval_<attack>.json``
(every test episode), lives in its run directory beside a ``checkpoint.pt`` and, while it
trains, a ``state.pt``; if the machine that trained it is replaced, the run directory is
gone, and the sweep can neither report the run nor tell that it is finished (it would train
it again). ``--records DIR`` keeps those two files of every finished run evaluated with the
sweep's settings in ``DIR/<method>_<task>_s<seed>/`` (a few hundred KB per run: commit them;
the policy itself is released with ``--export``), and on any later machine:

* a run of the grid that is not finished in ``--out`` but has a record is *recorded*: it is
  not trained again, its episodes are pooled in the report with those of the runs in
  ``--out``, ``--status`` counts it as done;
* a record evaluated with other settings is left out, with a note, and its run is not
  trained either (re-evaluate its released policy, or remove the record to retrain it);
* a run finished in ``--out`` is used as it is (and its record is written or updated).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from rgcrl_trl.run_files import atomic_open

from .planning import EvalSettings, Run, is_evaluated, is_trained


def record_of(run: Run, directory) -> Run:
    """The recorded copy of ``run`` in the records folder ``directory``."""
    return Run(run.method, run.task, run.seed, Path(directory), record=True)


def with_records(runs: Sequence[Run], settings: EvalSettings, directory
                 ) -> tuple[list[Run], list[str]]:
    """The grid with each run that is not finished in ``--out`` replaced by its record, if
    it has one; a record evaluated with other settings drops its run (nothing to train, nothing
    to report). Returns the runs and one note per record used or left out."""
    kept, notes = [], []
    for run in runs:
        rec = record_of(run, directory)
        if is_trained(run) or not rec.summary.is_file():
            kept.append(run)
        elif is_evaluated(rec, settings):
            kept.append(rec)
            notes.append(f"{run.name}: finished, recorded in {rec.dir} (no checkpoint here): "
                         "reported from its record, not trained again")
        else:
            notes.append(f"{run.name}: its record {rec.dir} was evaluated with other settings "
                         "and its checkpoint is not here: left out of the report and not "
                         "trained (evaluate its released policy, or remove the record to "
                         "train it again)")
    return kept, notes


def save_records(runs: Sequence[Run], settings: EvalSettings, directory) -> list[str]:
    """Write (or update) the record of every finished run of ``--out`` evaluated with
    ``settings``; one note per record written."""
    notes = []
    for run in runs:
        if run.record or not (is_trained(run) and is_evaluated(run, settings)):
            continue
        rec = record_of(run, directory)
        changed = []
        for src, dst in ((run.summary, rec.summary),
                         (run.eval_json(settings.attack), rec.eval_json(settings.attack))):
            data = src.read_bytes()
            if not dst.is_file() or dst.read_bytes() != data:
                with atomic_open(dst) as fh:  # a record is never left half-written
                    fh.write(data)
                changed.append(dst.name)
        if changed:
            notes.append(f"{run.name}: record {rec.dir} written ({', '.join(changed)})")
    return notes
