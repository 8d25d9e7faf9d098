"""The files of a run directory ``<out_dir>/<exp_name>/``: their names and format, how they
are written and read, and the directory's lock.

* ``state.pt`` — everything a stopped run needs to continue (:mod:`rgcrl_trl.resume`).
* ``checkpoint.pt`` — the final state dicts (for evaluation), written once a run completes
  (:class:`rgcrl_trl.training.FinalArtifacts`); rebuilt into networks by
  :mod:`rgcrl_trl.policy_loading`.
* ``.lock`` — held by the process that trains the run (:func:`lock_run_dir`).

Every file is written to ``<name>.tmp``, fsynced, then renamed over the old one, so a kill
during a write leaves the previous file intact; every file is read with
``torch.load(weights_only=True)``, so loading never executes code from it.
"""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any

import torch

CHECKPOINT_FORMAT = 1
STATE_FILE = "state.pt"
CHECKPOINT_FILE = "checkpoint.pt"
LOCK_FILE = ".lock"
#: key of a state.pt (and summary.json) listing where its run's replay buffer was dropped
REPLAY_DROPPED = "replay_dropped"


@contextlib.contextmanager
def atomic_open(path: str | Path):
    """A binary file handle on ``path.tmp``; on success fsync, then rename to ``path``: a reader
    never sees a partial file (on failure the tmp file is removed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` through :func:`atomic_open`."""
    with atomic_open(path) as fh:
        torch.save(obj, fh)


def atomic_write_json(obj: Any, path: str | Path, indent: int = 2) -> None:
    """``json.dumps`` through :func:`atomic_open` (numbers of numpy/torch as floats)."""
    with atomic_open(path) as fh:
        fh.write(json.dumps(obj, indent=indent, default=float).encode())


class DamagedFileError(ValueError):
    """A file that is not a whole ``torch.save`` file (empty, cut short, a broken zip archive,
    as opposed to one holding an object ``weights_only`` refuses); the message says what to do."""


def load_checkpoint(path: str | Path, kind: str | None = "checkpoint") -> dict:
    """Load a ``checkpoint.pt`` (or, ``kind="state"``, a ``state.pt``; ``kind="policy"``, a
    released policy of :mod:`rgcrl_trl.export`; ``kind=None``: any) with
    ``weights_only=True``: never executes code from the file."""
    path = Path(path)
    what = kind or "checkpoint"
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {str(path)!r}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle.UnpicklingError and friends
        reason = (str(err).strip().splitlines() or [type(err).__name__])[0].split(". ")[0]
        if isinstance(err, EOFError) or "PytorchStreamReader" in str(err):
            raise DamagedFileError(
                f"{str(path)!r} is damaged (truncated?): delete it to start over, or restore "
                f"it from a copy ({reason})") from None
        raise ValueError(
            f"refusing to load {str(path)!r}: it is not a plain-weights {what} ({reason})"
        ) from None
    kinds = ("checkpoint", "state", "policy") if kind is None else (kind,)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT \
            or ckpt.get("kind", "checkpoint") not in kinds:
        raise ValueError(f"{str(path)!r} is not an rgcrl-trl {' or '.join(kinds)} "
                         f"(format {CHECKPOINT_FORMAT})")
    return ckpt


_HELD_LOCKS: dict[Path, int] = {}   # run-dir lock file -> fd, for this process


def lock_run_dir(run_dir: str | Path) -> None:
    """Hold an exclusive lock on ``run_dir/.lock`` for this process, so that two processes
    never train (and write ``state.pt`` of) the same run.

    ``flock`` locks are released by the OS when the process ends, however it ends (SIGKILL
    included), so a killed run never leaves a stale lock. Taking it again in the process that
    holds it is a no-op; :func:`release_run_locks` gives it back. Raises ``ConfigError``
    naming the pid that holds it. A no-op where ``fcntl`` does not exist (Windows).
    """
    from rgcrl_trl.config import ConfigError

    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return
    path = (Path(run_dir) / LOCK_FILE).resolve()
    if path in _HELD_LOCKS:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise ConfigError(f"{str(run_dir)!r} is being trained by another process (pid "
                          f"{holder}); wait for it to end, or stop it (SIGTERM) and pass "
                          f"resume=true") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD_LOCKS[path] = fd


def release_run_locks() -> None:
    """Give back every run-dir lock this process holds."""
    while _HELD_LOCKS:
        _, fd = _HELD_LOCKS.popitem()
        os.close(fd)   # closing the descriptor releases its flock

