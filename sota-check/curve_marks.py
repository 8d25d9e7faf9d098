"""A run's learning curve at fixed marks (the curve tables of docs/tuned.md):

    python sota-check/curve_marks.py docs/curves/rgcrl_Push_tuned_s0.json

Prints two things about the per-epoch clean test success (``eval/success_rate``):

* its mean over the last ``--window`` epochs at each env-step mark of ``--at``: the window
  ends at the last test with ``env_steps`` at or below the mark (at the tuned protocol a test
  every 2 epochs, so a 10-epoch window is the mean of 5 tests);
* from when it passes ``--threshold``: the env steps at the end of the first full window whose
  mean is at or above it, or ``never``.

``-`` stands for a mark the curve has not reached.
"""
import argparse
import json
import statistics
from pathlib import Path

SUCCESS = "eval/success_rate"
WINDOW_EPOCHS = 10   # epochs per mean
THRESHOLD = 0.95     # the success a run has learned the task at


def _window(curve: list[dict], end: int, epochs: int) -> list[float]:
    """The clean successes of the tests in the ``epochs`` epochs ending at ``curve[end]``."""
    last = curve[end]["epoch"]
    return [r[SUCCESS] for r in curve[:end + 1] if r["epoch"] > last - epochs]


def mean_at(curve: list[dict], env_steps: int, epochs: int) -> float | None:
    """The ``epochs``-epoch mean clean success at the last test at or below ``env_steps``
    (None if the curve ends before the mark or starts after it)."""
    if curve[-1]["env_steps"] < env_steps or curve[0]["env_steps"] > env_steps:
        return None
    end = max(i for i, r in enumerate(curve) if r["env_steps"] <= env_steps)
    return statistics.fmean(_window(curve, end, epochs))


def passes_from(curve: list[dict], threshold: float, epochs: int) -> int | None:
    """Env steps at the end of the first full ``epochs``-epoch window with mean success
    >= ``threshold`` (None if there is none)."""
    # epochs between two tests; the run's first test is that many epochs into it
    gap = curve[1]["epoch"] - curve[0]["epoch"] if len(curve) > 1 else curve[0]["epoch"]
    start = curve[0]["epoch"] - gap   # the epoch the curve's first window starts after
    for end, row in enumerate(curve):
        full = row["epoch"] - epochs >= start
        if full and statistics.fmean(_window(curve, end, epochs)) >= threshold:
            return row["env_steps"]
    return None


def check_curve(curve: list[dict], source: str) -> None:
    """Exit with a message naming ``source`` if ``curve`` cannot be read as a learning curve."""
    if not curve:
        raise SystemExit(f"{source}: the curve is empty")
    epochs = [r["epoch"] for r in curve]
    if any(b <= a for a, b in zip(epochs, epochs[1:])):
        raise SystemExit(f"{source}: the epochs are not increasing ({epochs[:8]} ...)")
    missing = [r["epoch"] for r in curve if SUCCESS not in r]
    if missing:
        raise SystemExit(f"{source}: no {SUCCESS!r} at epoch(s) {missing[:5]}")


def _steps(text: str) -> int:
    """``100k`` / ``1M`` / ``250000`` -> env steps."""
    t = text.strip().lower()
    scale = {"k": 1_000, "m": 1_000_000}.get(t[-1:], 1)
    try:
        value = float(t[:-1] if scale > 1 else t) * scale
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an env-step count: {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"an env-step mark must be > 0, got {text!r}")
    return int(value)


def kilo_steps(env_steps: int) -> str:
    return f"{env_steps / 1000:g} k"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("progress", help="a run's progress.json or summary.json (its 'curve')")
    p.add_argument("--at", default="100k,200k,300k,400k,500k,700k",
                   help="comma-separated env-step marks (default 100k,200k,300k,400k,500k,700k)")
    p.add_argument("--window", type=int, default=WINDOW_EPOCHS,
                   help=f"epochs per mean (default {WINDOW_EPOCHS})")
    p.add_argument("--threshold", type=float, default=THRESHOLD,
                   help=f"success the window mean must reach (default {THRESHOLD})")
    args = p.parse_args(argv)
    if args.window < 1:
        p.error(f"--window must be >= 1, got {args.window}")
    if not 0.0 <= args.threshold <= 1.0:
        p.error(f"--threshold must be in [0, 1], got {args.threshold}")
    try:
        marks = [_steps(m) for m in args.at.split(",")]
    except argparse.ArgumentTypeError as err:
        p.error(f"--at: {err}")
    curve = json.loads(Path(args.progress).read_text())["curve"]
    check_curve(curve, args.progress)
    means = [mean_at(curve, m, args.window) for m in marks]
    print(f"{args.window}-epoch clean mean at " + " / ".join(kilo_steps(m) for m in marks) + ": "
          + " / ".join("-" if v is None else f"{v:.2f}" for v in means))
    first = passes_from(curve, args.threshold, args.window)
    print(f"{args.window}-epoch clean mean >= {args.threshold:g} from: "
          + ("never" if first is None else kilo_steps(first))
          + f" (curve to {kilo_steps(curve[-1]['env_steps'])})")


if __name__ == "__main__":
    main()
