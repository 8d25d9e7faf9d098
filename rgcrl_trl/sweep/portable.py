"""Carrying a sweep's unfinished runs to another machine (``--save-portable DIR``,
``--restore-portable DIR``).

A ``state.pt`` holds its run's whole replay buffer (~230 bytes per stored env step: over
100 MB for a Push run), so it stays on the machine that trained it, and is lost if that
machine does not come back. ``--save-portable DIR`` writes ``DIR/<method>_<task>_s<seed>.pt``
for every run of the grid that has a ``state.pt`` and has not finished: the state less its
replay buffer (:func:`rgcrl_trl.resume.without_replay`), a few MB, small enough to
commit. On a new machine ``--restore-portable DIR`` puts each one back as its run's
``state.pt``, and the usual sweep command resumes it, from an empty buffer that it refills
before it learns again (``replay.refill_transitions``; the drop is recorded in the run's
``summary.json``). A run that has a ``state.pt`` of its own (the exact
one) or has finished is never overwritten.
"""
from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from rgcrl_trl.resume import save_portable_state
from rgcrl_trl.run_files import STATE_FILE, atomic_torch_save, load_checkpoint

from .planning import Run, is_trained


def portable_path(run: Run, directory) -> Path:
    return Path(directory) / f"{run.name}.pt"


def save_portable(runs: Iterable[Run], directory) -> list[str]:
    """Write the portable state of every unfinished run with a ``state.pt``; one note each."""
    notes = []
    for run in runs:
        state = run.dir / STATE_FILE
        if is_trained(run) or not state.is_file():
            continue
        dst = portable_path(run, directory)
        if dst.is_file() and dst.stat().st_mtime >= state.stat().st_mtime:
            notes.append(f"{run.name}: {dst} is up to date")
            continue
        drop = save_portable_state(state, dst)
        notes.append(f"{run.name}: {dst} ({dst.stat().st_size / 2**20:.1f} MB, at env step "
                     f"{drop['env_steps']}; {drop['transitions']} replay transitions left out)")
    return notes


def restore_portable(runs: Iterable[Run], directory) -> list[str]:
    """Copy ``DIR/<run>.pt`` to the run's ``state.pt`` where the run has none and has not
    finished; one note per portable state found."""
    notes = []
    for run in runs:
        src = portable_path(run, directory)
        if not src.is_file():
            continue
        dst = run.dir / STATE_FILE
        if is_trained(run):
            notes.append(f"{run.name}: finished; {src} left unused")
        elif dst.is_file():
            notes.append(f"{run.name}: has its own {dst} (with its replay buffer); "
                         f"{src} left unused")
        else:
            # read once: refuses anything but a state, then written as every state.pt is
            atomic_torch_save(load_checkpoint(src, kind="state"), dst)
            notes.append(f"{run.name}: {dst} restored from {src}; it resumes from an empty "
                         "replay buffer")
    return notes
