"""Execution: run the planned jobs as subprocesses, locally or as Ray tasks.

Runs go to a local pool of ``--workers`` concurrent subprocesses (:func:`execute_local`; one
run's train and evaluation stay in order), or with ``--ray ADDRESS`` (``local`` starts a Ray on
this machine) each train and evaluation is a ``ray.remote`` task of one CPU
(:func:`execute_ray`); Ray is the optional extra ``pip install -e .[ray]``. On a cluster,
``--out`` must be on a file system every node sees, and every node needs this checkout at the
same path. Both run each command through :func:`run_command`.
"""
from __future__ import annotations

import os
import subprocess
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from .planning import ROOT, EvalSettings, Job, Run, _eval_command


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


def _resolve(job: Job, settings: EvalSettings) -> Callable[[str, list[str] | None], list[str]]:
    """``command(step, cmd)``: the evaluation's command line is built when it is due."""
    def command(step: str, cmd):
        return _eval_command(job.run, settings) if step == "eval" else cmd
    return command


def execute_local(jobs: Sequence[Job], settings: EvalSettings, *, workers: int = 1,
                  runner: Callable[[Sequence[str], str], int] | None = None,
                  on_done: Callable[[Run], None] | None = None) -> dict[str, int]:
    """Run the jobs on a pool of ``workers`` threads, each driving its run's subprocesses in
    order; returns ``{"<run>.<step>": exit status}`` (-1: not run, the previous step failed).
    ``runner(cmd, log)`` runs one command (default :func:`run_command`); ``on_done(run)`` is
    called as soon as all of a run's steps exited 0, before the other jobs end (the sweep
    keeps the run's record there, so that a sweep stopped later loses none of it)."""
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
        if on_done is not None and all(v == 0 for v in status.values()):
            on_done(job.run)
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
