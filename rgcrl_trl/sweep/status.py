"""Where each run of a sweep stands (``python -m rgcrl_trl.sweep ... --status``): finished and
evaluated, finished, recorded (:mod:`.records`), stopped (with a ``state.pt`` to resume from),
training, or not started;
env steps done of the total the recipe and overrides ask for, and the hours left at the run's
own recent speed (over its last ``SPEED_EPOCHS`` epochs, so that a slow stretch long ago, a
third job beside it in an earlier session, does not weigh on the estimate; for a run not
started yet: the mean speed of the same method's runs on the same task, those in ``--out``
before any record (:mod:`.records`) trained elsewhere, marked ``~``). It
reads the runs' files only: it neither trains nor evaluates.
"""
from __future__ import annotations

import time
from collections.abc import Iterable, Sequence

from rgcrl_trl.run_files import STATE_FILE

from .planning import RECIPES, EvalSettings, Run, _read_json, is_evaluated, is_trained

#: a run whose ``progress.json`` changed this recently (seconds) is taken to be training now
RECENT_S = 900
#: the run's speed is measured over its last this many epochs (its whole life if shorter)
SPEED_EPOCHS = 20


def recent_speed(curve: Sequence[dict], epochs: int = SPEED_EPOCHS) -> float | None:
    """Env steps per second of training time over the curve's last ``epochs`` points.

    ``time/elapsed_s`` counts training time only (a resumed run carries it on from its
    ``state.pt``), so the time between sessions is not in it."""
    if not curve:
        return None
    last = curve[-1]
    done, elapsed = float(last.get("env_steps", 0)), float(last.get("time/elapsed_s", 0.0))
    if len(curve) > 1:
        first = curve[max(0, len(curve) - 1 - epochs)]
        steps = done - float(first.get("env_steps", 0))
        seconds = elapsed - float(first.get("time/elapsed_s", 0.0))
        if steps > 0 and seconds > 0:
            return steps / seconds
    return done / elapsed if done and elapsed > 0 else None


def total_env_steps(run: Run, overrides: Sequence[str] = ()) -> int:
    """The env steps the run trains for: its recipe's config with the sweep's overrides."""
    from rgcrl_trl.config import load_config
    from rgcrl_trl.pipeline import total_frames

    cfg = load_config(RECIPES / f"config_{run.method}.yaml",
                      [f"env.task={run.task}", *overrides])
    return total_frames(cfg)


def run_status(run: Run, settings: EvalSettings, total: int, now: float | None = None) -> dict:
    """One row: ``state``, ``env_steps``, ``total``, ``steps_per_s`` and ``hours_left``."""
    now = time.time() if now is None else now
    progress = run.dir / "progress.json"
    curve = _read_json(progress).get("curve") or _read_json(run.summary).get("curve") or []
    last = curve[-1] if curve else {}
    done = int(last.get("env_steps", 0))
    speed = recent_speed(curve)
    if run.record:
        state = f"evaluated (record in {run.out})"
        done = max(done, total)
    elif is_trained(run):
        state = ("evaluated" if is_evaluated(run, settings)
                 else "trained; not evaluated with these settings")
        done = max(done, total)
    elif progress.is_file() and now - progress.stat().st_mtime < RECENT_S:
        state = "training"
    elif (run.dir / STATE_FILE).is_file():
        state = f"stopped, resumable ({STATE_FILE})"
    elif run.dir.is_dir():
        state = "stopped, no state.pt (retrains from scratch)"
    else:
        state = "not started"
    left = max(total - done, 0)
    hours = left / speed / 3600 if speed else None
    return {"run": run.name, "state": state, "env_steps": done, "total": total,
            "steps_per_s": speed, "hours_left": 0.0 if left == 0 else hours,
            "estimated": False}


def sweep_status(runs: Iterable[Run], settings: EvalSettings, overrides: Sequence[str] = (),
                 now: float | None = None) -> list[dict]:
    runs = list(runs)
    rows = [run_status(run, settings, total_env_steps(run, overrides), now) for run in runs]
    for run, row in zip(runs, rows):
        if row["steps_per_s"] is not None:
            continue
        peers = [(other.record, r["steps_per_s"]) for other, r in zip(runs, rows)
                 if (other.method, other.task) == (run.method, run.task)
                 and r["steps_per_s"] is not None and not r["estimated"]]
        # runs of this machine first: a record may have been trained on another, faster one
        peers = [v for rec, v in peers if not rec] or [v for _, v in peers]
        if peers:
            speed = sum(peers) / len(peers)
            row.update(steps_per_s=speed, estimated=True,
                       hours_left=(row["total"] - row["env_steps"]) / speed / 3600)
    return rows


def format_status(rows: Sequence[dict]) -> str:
    lines = ["| run | state | env steps done / total | env steps/s | hours left (its speed) |",
             "| --- | --- | --- | --- | --- |"]
    for r in rows:
        mark = "~" if r["estimated"] else ""
        speed = "-" if r["steps_per_s"] is None else f"{mark}{r['steps_per_s']:.1f}"
        hours = "?" if r["hours_left"] is None else f"{mark}{r['hours_left']:.1f}"
        lines.append(f"| {r['run']} | {r['state']} | {r['env_steps']:,} / {r['total']:,} | "
                     f"{speed} | {hours} |")
    known = [r["hours_left"] for r in rows if r["hours_left"] is not None]
    unknown = sum(r["hours_left"] is None for r in rows)
    lines.append(f"\n{sum(known):.1f} core-hours left (~: at the speed of the method's other "
                 "runs)" + (f"; {unknown} run(s) without any speed to go by" if unknown else "")
                 + ".")
    return "\n".join(lines) + "\n"
