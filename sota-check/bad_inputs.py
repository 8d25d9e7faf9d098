"""Print the error each bad input gets (config, checkpoint and CLI mistakes), as a markdown table.

    python sota-check/bad_inputs.py

Every input must fail before any training work with an error that names the bad field or
file; the script exits 1 if one does not fail, or fails with an unexpected exception type.
"""
from __future__ import annotations

import pickle
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TINY = ["collector.epochs=1", "collector.episodes_per_epoch=1", "collector.learning_steps=1",
        "eval.episodes=1", "eval.final_episodes=1", "replay.batch_size=8", "logger.backend=none",
        "logger.progress_bar=false"]

CASES = [  # (recipe, overrides, what it is)
    ("td3_her", ["env.task=Stack2"], "unknown task"),
    ("td3_her", ["env.tsk=Reach"], "unknown config key"),
    ("td3_her", ["attack.delta_a=-0.1"], "negative budget"),
    ("td3_her", ["attack.omega=1.5"], "omega outside [0, 1]"),
    ("rgcrl", ["rgcac.beta=-0.1"], "beta < 0"),
    ("td3_her", ["replay.batch_size=512", "replay.buffer_transitions=100"], "batch larger than the buffer"),
    ("td3_her", ["optim.lr_critic=nan"], "non-finite learning rate"),
    ("td3_her", ["optim.gamma=abc"], "a string for a number"),
    ("td3_her", ["collector.epochs=2.5"], "a float for an integer"),
    ("td3_her", ["replay.her_strategy=past"], "unknown HER strategy"),
    ("td3_her", ["optim.on_nonfinite=ignore"], "unknown non-finite policy"),
    ("td3_her", ["resume=true", "logger.exp_name=never_ran"], "resume without a checkpoint"),
    ("td3_her", ["epochs"], "an override without '='"),
]


def _last_line(text: str) -> str:
    lines = [ln for ln in text.strip().splitlines() if ln.strip()]
    return lines[-1] if lines else "(no output)"


def main() -> int:
    out = Path(tempfile.mkdtemp(prefix="bad_inputs_"))
    rows, bad = [], 0
    for recipe, overrides, what in CASES:
        cmd = [sys.executable, str(ROOT / "recipes" / f"{recipe}.py"), *TINY,
               f"logger.out_dir={out}", *overrides]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
        err = _last_line(proc.stderr)
        ok = proc.returncode == 2 and err.startswith("error: ")
        bad += not ok
        rows.append((what, f"`{recipe}.py {' '.join(overrides)}`", err.replace("|", "\\|"), ok))

    # a run directory that already holds a run, a changed config on resume, files
    subprocess.run([sys.executable, str(ROOT / "recipes" / "td3_her.py"), *TINY,
                    f"logger.out_dir={out}", "logger.exp_name=done", "checkpoint.keep_state=true"],
                   cwd=ROOT, capture_output=True, check=True)
    for what, extra, expect in [
        ("a fresh run over a saved run", [], "error: "),
        ("resume with a changed config", ["resume=true", "optim.lr_actor=0.5"], "error: "),
    ]:
        proc = subprocess.run([sys.executable, str(ROOT / "recipes" / "td3_her.py"), *TINY,
                               f"logger.out_dir={out}", "logger.exp_name=done", *extra],
                              cwd=ROOT, capture_output=True, text=True)
        err = _last_line(proc.stderr)
        ok = proc.returncode != 0 and expect in err
        bad += not ok
        rows.append((what, f"`td3_her.py logger.exp_name=done {' '.join(extra)}`",
                     err.replace("|", "\\|"), ok))
    evil = out / "evil.pt"
    with open(evil, "wb") as fh:
        pickle.dump({"format": 1, "actor": _Evil()}, fh)
    for what, path in [("a missing checkpoint", out / "missing.pt"),
                       ("a checkpoint carrying a pickle payload", evil)]:
        proc = subprocess.run([sys.executable, "-m", "rgcrl_trl.evaluate", str(path),
                               "--episodes", "1"], cwd=ROOT, capture_output=True, text=True)
        err = _last_line(proc.stderr)
        ok = proc.returncode != 0 and "owned" not in proc.stdout
        bad += not ok
        rows.append((what, f"`python -m rgcrl_trl.evaluate {path.name}`",
                     err.replace("|", "\\|"), ok))

    print("| bad input | command | error | fails cleanly |")
    print("| --- | --- | --- | --- |")
    for what, cmd, err, ok in rows:
        print(f"| {what} | {cmd} | {err} | {'yes' if ok else '**no**'} |")
    return 1 if bad else 0


class _Evil:
    def __reduce__(self):
        return (print, ("owned",))


if __name__ == "__main__":
    sys.exit(main())
