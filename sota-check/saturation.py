"""Actor saturation (why a method may sit far below the paper): the share of a
deterministic policy's action components at the bound of its tanh, over clean test episodes.

    python sota-check/saturation.py --task Push [--methods td3_her,rgcrl] [--seeds 0]
        [--episodes 10] [--bound 0.99] [--json docs/saturation/Push.json]
    python sota-check/saturation.py --paths runs/sweep/td3_her_PickAndPlace_s0/state.pt
    python sota-check/saturation.py --paths REV:docs/curves/state/<commit>/td3_her_PickAndPlace_s0.pt

Each policy (a released ``models/<task>/<method>_s<seed>.pt``, or any checkpoint or state a
path names; ``REV:PATH`` reads a committed version, e.g. a portable state of a run in
progress, with ``git show``) plays ``--episodes`` clean test episodes, the Table II test env's (seed
``123456 + seed``), deterministically, as in :func:`rgcrl_trl.rollouts.evaluate_policy`. Per
policy it prints the share of action components with ``|a| / a_max > bound`` (all, and per
action dimension), the mean ``|a| / a_max``, and the clean success of those episodes.

An actor that saturates has a bang-bang policy: TD3-HER Push s1 collapsed that way (the
original HER code's action L2 penalty prevents it; Table I's losses have none). Its Eq. 4
robustness then says little, since a saturated action does not move under small attacks.

What it does not do: it does not attack, and it is not part of Table II (10 episodes).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "sota-check"))
from audit import select  # noqa: E402  (the released policies of a task)

from rgcrl_trl.envs import make_env  # noqa: E402
from rgcrl_trl.policy_loading import load_policy_weights  # noqa: E402
from rgcrl_trl.evaluate import load_policy  # noqa: E402
from rgcrl_trl.sweep import DEFAULT_EVAL_SEED  # noqa: E402  (test env of seed s: + s)


@torch.no_grad()
def saturation(path: Path, episodes: int = 10, bound: float = 0.99) -> dict:
    """Actions of ``episodes`` clean test episodes of the policy in ``path``: the share at
    the bound (all components and per dimension), mean ``|a| / a_max``, clean success, and
    the env steps the policy was trained for (where the file records them)."""
    actor, _, cfg = load_policy(path)
    env_steps = load_policy_weights(path).get("env_steps")
    task, steps, seed = cfg["env"]["task"], cfg["env"]["episode_steps"], cfg["env"]["seed"]
    env = make_env(task, seed=DEFAULT_EVAL_SEED + seed, max_episode_steps=steps)
    a_max = env.action_spec.space.high.abs()
    actions, successes = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(steps, actor, break_when_any_done=True)
            actions.append(td["action"] / a_max)
            successes.append(float(td["next", "is_success"][-1].item()))
    env.close()
    a = torch.cat(actions).abs()
    at_bound = (a > bound).float()
    return {"path": str(path), "task": task, "seed": seed, "env_steps": env_steps,
            "episodes": episodes,
            "bound": bound, "saturated": float(at_bound.mean()),
            "saturated_per_dim": [round(float(x), 4) for x in at_bound.mean(0)],
            "mean_abs_action": float(a.mean()),
            "clean_success": sum(successes) / episodes}


def resolve(spec: str | Path, tmp: Path) -> Path | None:
    """The file ``spec`` names: a path, or ``REV:PATH`` written out of git into ``tmp``."""
    path = Path(spec)
    if path.is_file():
        return path
    rev, sep, rel = str(spec).partition(":")
    if not sep or not rev or not rel:
        return None
    blob = subprocess.run(["git", "show", f"{rev}:{rel}"], cwd=ROOT, capture_output=True)
    if blob.returncode != 0:
        return None
    out = tmp / f"{rev}_{Path(rel).name}"
    out.write_bytes(blob.stdout)
    return out


def label(spec: str | Path) -> str:
    """``spec`` relative to the checkout where it is a file in it (the table is committed)."""
    path = Path(spec).resolve()
    if Path(spec).is_file() and path.is_relative_to(ROOT):
        return str(path.relative_to(ROOT))
    return str(spec)


def table(rows: list[dict]) -> str:
    lines = [("| policy | env steps | episodes | at the bound | per action dimension | mean abs action "
              "| clean success |"), "| --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        dims = " / ".join(f"{x:.2f}" for x in r["saturated_per_dim"])
        lines.append(f"| {r['path']} | {r['env_steps'] or '-'} | {r['episodes']} | {r['saturated']:.2f} | {dims} | "
                     f"{r['mean_abs_action']:.2f} | {r['clean_success']:.2f} |")
    return "\n".join(lines) + "\n"


def add_policy_arguments(p: argparse.ArgumentParser) -> None:
    """``--task`` / ``--methods`` / ``--seeds`` (released policies) or ``--paths``; ``--json``."""
    p.add_argument("--task", default=None, help="every released policy of models/<task>/")
    p.add_argument("--methods", default=None, help="comma-separated (with --task)")
    p.add_argument("--seeds", default=None, help="comma-separated (with --task)")
    p.add_argument("--paths", default=None, help="comma-separated checkpoint / state / policy files")
    p.add_argument("--json", default=None, help="also write the rows to this file")


def policy_rows(p: argparse.ArgumentParser, args, measure) -> list[dict]:
    """``measure(path)`` of every policy the arguments of :func:`add_policy_arguments` name,
    each row with its ``path`` label, written to ``--json`` if given; a bad choice of
    policies, or a ``ValueError`` of ``measure``, ends with ``p.error``."""
    if (args.task is None) == (args.paths is None):
        p.error("give --task (released policies) or --paths, one of the two")
    if args.task is not None:
        paths = [path for _, _, path in select(args.task, args.methods, args.seeds)]
        if not paths:
            p.error(f"no released policy under models/{args.task}/ matches")
    else:
        paths = [x.strip() for x in args.paths.split(",") if x.strip()]
    with tempfile.TemporaryDirectory() as tmp:
        files = {spec: resolve(spec, Path(tmp)) for spec in paths}
        missing = [str(spec) for spec, path in files.items() if path is None]
        if missing:
            p.error(f"no such file, nor a committed REV:PATH: {', '.join(missing)}")
        rows = []
        for spec, path in files.items():
            try:
                rows.append({**measure(path), "path": label(spec)})
            except ValueError as err:
                p.error(str(err))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n")
    return rows


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    add_policy_arguments(p)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--bound", type=float, default=0.99,
                   help="|a| / a_max above this counts as saturated (0 < bound < 1)")
    args = p.parse_args(argv)
    if args.episodes <= 0:
        p.error(f"--episodes must be > 0, got {args.episodes}")
    if not 0.0 < args.bound < 1.0:
        p.error(f"--bound must be in (0, 1), got {args.bound}")
    rows = policy_rows(p, args, lambda path: saturation(path, args.episodes, args.bound))
    print(table(rows), end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
