"""Released policies: a trained actor as a small file anyone can evaluate, attack or fine-tune.

    python -m rgcrl_trl.export runs/sweep/rgcrl_Reach_s0/checkpoint.pt models/Reach/rgcrl_s0.pt \
        [--commit <sha>] [--eval runs/sweep/rgcrl_Reach_s0/eval_mixed.json]

A policy file holds only what acting needs: the actor's and the input normaliser's state
dicts, the run's config (task, method sections, attack budget), the commit that trained it,
its env steps, where its replay buffer was dropped if it was (a run resumed from a portable
state, ``rgcrl_trl.resume``) and, when given, the Table II figures of its evaluation.
No optimiser, critic or replay state: tens of kB to a few hundred, not the checkpoint's
megabytes.

It loads like a checkpoint: ``rgcrl_trl.evaluate.load_policy(path)`` and the evaluation CLI
(``python -m rgcrl_trl.evaluate models/Reach/rgcrl_s0.pt --attack mixed``), both with
``torch.load(weights_only=True)``. The critic attack needs a critic and refuses a policy file.

What it does not do: it does not copy the critic (fine-tuning starts a new critic) and it does
not check that the source run finished (a ``state.pt`` exports the networks it holds now).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from rgcrl_trl.policy_loading import load_policy_weights
from rgcrl_trl.run_files import (CHECKPOINT_FILE, CHECKPOINT_FORMAT, REPLAY_DROPPED,
                                 atomic_torch_save)
from rgcrl_trl.protocol import attacked_at

__all__ = ["export_policy", "code_commit", "policy_summary", "write_index"]

POLICY_KIND = "policy"


def code_commit(path: str | Path | None = None) -> str | None:
    """The git commit of the code at ``path`` (default: this package), with ``-dirty`` when
    the work tree has uncommitted changes; ``None`` outside a git checkout."""
    where = Path(path) if path is not None else Path(__file__).resolve().parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=where,
                              capture_output=True, text=True, timeout=10, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"],
                               cwd=where, capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")


def recipe_method(config: dict) -> str:
    """The recipe (``td3_her``, ``rgcrl``, ...) that wrote a saved config, from its sections."""
    for section, name in (("adversary", "adversary"), ("rgcac", "rgcrl"), ("sac", "sac_her"),
                          ("rddpg", "rddpg_her")):
        if section in config:
            return name
    return "td3_her"


def policy_summary(result: dict) -> dict:
    """Table II figures of an evaluation JSON (``rgcrl_trl.evaluate --json``), scale 1."""
    row = attacked_at(result, 1.0)
    out = {"test_episodes": result.get("episodes"), "test_seed": result.get("seed"),
           "clean_success": result["clean"]["success_rate"]}
    if row is not None:
        out.update(attack=result.get("attack"), attacked_success=row["success_rate"],
                   robustness=row["robustness"], delta_m=row.get("delta_m"),
                   delta_a=row.get("delta_a"))
    return out


def _summary_drops(src: str | Path) -> list:
    """The drops recorded in the ``summary.json`` beside a ``checkpoint.pt``: a run finished
    before checkpoints carried ``replay_dropped`` recorded them there only."""
    summary = Path(src).with_name("summary.json")
    if Path(src).name != CHECKPOINT_FILE or not summary.is_file():
        return []
    return json.loads(summary.read_text()).get(REPLAY_DROPPED, [])


def export_policy(src: str | Path, dst: str | Path, *, commit: str | None = None,
                  evaluation: dict | None = None) -> dict:
    """Write the policy file ``dst`` from a run's ``checkpoint.pt`` or ``state.pt``.

    ``commit`` defaults to the one the run recorded, else raises (a released policy names the
    code that trained it). ``evaluation`` (an eval JSON's dict) adds its Table II figures.
    Returns the file's metadata (everything but the weights).
    """
    weights = load_policy_weights(src)
    config = weights["config"]
    commit = commit or weights.get("commit")
    if not commit:
        raise ValueError(f"{str(src)!r} records no commit; pass commit= (the run's code)")
    meta = {"task": config["env"]["task"], "method": recipe_method(config),
            "seed": config["env"]["seed"], "commit": commit, "env_steps": weights.get("env_steps")}
    dropped = weights.get(REPLAY_DROPPED) or _summary_drops(src)
    if dropped:   # not the uninterrupted run: the release says where its buffer was dropped
        meta[REPLAY_DROPPED] = dropped
    if evaluation is not None:
        meta["evaluation"] = policy_summary(evaluation)
    Path(dst).parent.mkdir(parents=True, exist_ok=True)
    atomic_torch_save({"format": CHECKPOINT_FORMAT, "kind": POLICY_KIND, "config": config,
                       "actor": weights["actor"], "normalizer": weights["normalizer"],
                       **meta}, dst)
    return meta


INDEX_HEAD = """# Released policies

Trained actors (with their input normaliser and config) of the Table II runs, small enough to
keep in the repository. Load one with `rgcrl_trl.evaluate.load_policy(path)` or test it with
`python -m rgcrl_trl.evaluate models/<task>/<method>_s<seed>.pt --attack mixed` (both read it
with `torch.load(weights_only=True)`). Written by `python -m rgcrl_trl.export`; this table by
`python -m rgcrl_trl.export --index INDEX_DIR`. The figures are the run's Table II evaluation
(100 test episodes, test seed 123456 + seed, the attack of `recipes/config_<method>.yaml` at
the time of export; robustness = mean over steps of Eq. 4). A `*_partial.pt` file holds the
networks of a run that had not finished (its `state.pt`; the env steps say how far): not a
Table II policy. The commit is the code that finished the run. "buffer dropped at N": the run
was resumed from a portable state at env step N, without its replay buffer, so it is not the
uninterrupted run (docs/runs.md gives each run's commits and history).
`adversaries/<task>/x<budget scale>_<reward>[_<map>]/<victim>.pt` are learned
adversaries (`recipes/adversary.py`, method `adversary`, trained by
`sota-check/adversaries.py` against `models/<task>/<victim>.pt`); test a victim under one
with `--attack learned:<file>` at the budget scale it was trained at.
`ablations/<name>/<task>/<method>_s<seed>.pt` are runs outside the Table II protocol (the
setting `<name>` changed; docs/results.md has each one's command): not Table II policies, and
`--policies models` does not read them. `tuned/<task>/<method>_s<seed>.pt` are the runs of
Table II at the tuned protocol (`protocol=tuned`, docs/table2/tuned; their own index is
`tuned/README.md`). Table II from these files
with your checkout's code, without training: `python -m rgcrl_trl.sweep --policies models
--tasks Reach,Push --seeds 0,1,2,3,4 --out runs/released --episodes 100` (docs/evaluation.md).

| file | task | method | seed | commit | env steps | clean success | attacked success | robustness (f) | attack, budget |
| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |
"""


def write_index(models_dir: str | Path) -> Path:
    """``<models_dir>/README.md``: one row per policy file under ``models_dir``."""
    from rgcrl_trl.run_files import load_checkpoint

    root = Path(models_dir)
    rows = []
    for path in sorted(root.rglob("*.pt")):
        m = load_checkpoint(path, kind=POLICY_KIND)
        e = m.get("evaluation", {})

        def f(key, fmt="{:.3f}"):
            return fmt.format(e[key]) if e.get(key) is not None else "-"
        budget = (f"{e.get('attack')}, {e.get('delta_m')} / {e.get('delta_a')}"
                  if "attack" in e else "-")
        steps = str(m["env_steps"]) + "".join(
            f" (buffer dropped at {d['env_steps']})" for d in m.get(REPLAY_DROPPED, []))
        rows.append(f"| `{path.relative_to(root)}` | {m['task']} | {m['method']} | {m['seed']} "
                    f"| `{m['commit']}` | {steps} | {f('clean_success')} "
                    f"| {f('attacked_success')} | {f('robustness', '{:.4f}')} | {budget} |")
    out = root / "README.md"
    head = INDEX_HEAD.replace("INDEX_DIR", root.as_posix())
    out.write_text(head + "\n".join(rows) + "\n")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m rgcrl_trl.export",
                                description=__doc__.split("\n")[0])
    p.add_argument("source", nargs="?", help="a run's checkpoint.pt or state.pt")
    p.add_argument("dest", nargs="?",
                   help="the policy file to write (models/<task>/<method>_s<seed>.pt)")
    p.add_argument("--index", default=None, metavar="DIR",
                   help="(re)write DIR/README.md, one row per policy file under DIR")
    p.add_argument("--commit", default=None, help="the commit that trained the run")
    p.add_argument("--eval", default=None, help="its evaluation JSON (Table II figures)")
    args = p.parse_args(argv)
    if args.index is not None and args.source is None:
        print(write_index(args.index))
        return 0
    if args.source is None or args.dest is None:
        p.error("give SOURCE and DEST (or --index DIR alone)")
    evaluation = None
    if args.eval is not None:
        if not Path(args.eval).is_file():
            p.error(f"evaluation JSON not found: {args.eval!r}")
        evaluation = json.loads(Path(args.eval).read_text())
    try:
        meta = export_policy(args.source, args.dest, commit=args.commit, evaluation=evaluation)
    except (FileNotFoundError, ValueError) as err:
        p.exit(2, f"{p.prog}: error: {err}\n")
    print(json.dumps({"dest": args.dest, **meta}), flush=True)
    if args.index is not None:
        print(write_index(args.index))
    return 0


if __name__ == "__main__":
    sys.exit(main())
