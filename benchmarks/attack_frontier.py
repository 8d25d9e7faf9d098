"""Attack strength against cost: every variant as a fraction of the exact vertex optimum.

    python benchmarks/attack_frontier.py --tasks Reach,Push --policies random,clone
    python benchmarks/attack_frontier.py --tasks Reach --checkpoint runs/sweep/td3_her_Reach_s0/checkpoint.pt
    python benchmarks/attack_frontier.py --json docs/attacks_frontier.json   # also write the rows

For every (task, policy) it collects ``--batch`` (256) states of the policy's own rollout, runs
:class:`~rgcrl_trl.attacks.vertex.VertexAttack` (every vertex of both L1 balls: the exact
maximiser of ``f`` for a locally linear policy) as the reference, then every attack variant of
:func:`variants` on the same states, and prints one markdown table per (task, policy):

* ``f / opt``: mean ``f`` of the variant over mean ``f`` of the vertex optimum (the issue's
  "fraction of the optimum"), and ``median ratio``: the median over states of the per-state
  ratio (states whose optimum is below 1e-8 are left out);
* ``ms / batch``: median CPU time (``time.thread_time``, torch at 1 thread) of one call on the
  batch over ``--repeats`` calls, after a warm-up call; on a shared machine CPU time is the
  stable figure, ``x fwd`` the same as a multiple of one batched policy forward.

Policies: ``random`` (fresh actor, normaliser fitted on its rollout), ``clone`` (the actor
trained by behaviour cloning on a scripted high-gain controller ``a = tanh(k (g - x_ee))``,
``k = 10``: smooth and saturating like a trained policy), and any ``--checkpoint`` (a recipe's
``checkpoint.pt`` or a run's ``state.pt``).

What it does not do: it does not measure success rates (``rgcrl_trl.evaluate``), and its
states are on-policy states of the attacked policy, not of the replay buffer.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule

from rgcrl_trl.attacks import make_attack
from rgcrl_trl.attacks.measure import collect_states
from rgcrl_trl.policy_loading import load_policy
from rgcrl_trl.attacks.vertex import VertexAttack
from rgcrl_trl.config import load_config
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic

ROOT = Path(__file__).resolve().parents[1]


def variants() -> dict[str, tuple[str, dict]]:
    """name -> (attack name, its arguments besides the budget)."""
    v = {
        "whitebox normalized J=10 (old default)": ("whitebox", dict(step_rule="normalized",
                                                                    steps=10)),
        "whitebox normalized J=10, proj. every step, 1.0": (
            "whitebox", dict(step_rule="normalized", steps=10, project_every_step=True,
                             step_size=1.0)),
        "whitebox paper Eq. 8 J=10": ("whitebox", dict(step_rule="paper", steps=10)),
    }
    for j in (1, 2, 3, 5):
        v[f"whitebox frank_wolfe J={j}"] = ("whitebox", dict(step_rule="frank_wolfe", steps=j))
    for j, r in ((1, 2), (2, 2), (2, 3), (3, 2)):
        v[f"whitebox frank_wolfe J={j}, {r} starts"] = (
            "whitebox", dict(step_rule="frank_wolfe", steps=j, restarts=r))
    for k in (1, 2, 4):
        v[f"whitebox jacobian, {k} candidate{'s' if k > 1 else ''}"] = (
            "whitebox", dict(step_rule="jacobian", candidates=k))
    for n in (10, 40):
        v[f"random search n={n}"] = ("random", dict(n_samples=n))
    v["random vertex search n=10"] = ("random", dict(n_samples=10, vertices=True))
    v["blackbox I=10 C=256, old candidates (uniform + local)"] = (
        "blackbox", dict(iterations=10, n_candidates=256, vertex_frac=0.0, local_frac=0.5))
    for c in (16, 32, 64):
        v[f"blackbox I=10 C={c}, vertex candidates"] = (
            "blackbox", dict(iterations=10, n_candidates=c))
    v["blackbox I=10 C=16, vertex candidates, UCB beta=32"] = (
        "blackbox", dict(iterations=10, n_candidates=16, beta=32.0))
    v["blackbox I=5 C=16, vertex candidates"] = ("blackbox", dict(iterations=5))
    return v


class _Controller(torch.nn.Module):
    def __init__(self, gain: float):
        super().__init__()
        self.gain = gain

    def forward(self, observation, desired_goal):
        return torch.tanh(self.gain * (desired_goal - observation[..., :3]))


def clone_policy(task: str, seed: int, gain: float = 10.0, steps: int = 600):
    """An actor trained by behaviour cloning on the scripted controller (module docstring)."""
    env = make_env(task, seed=seed)
    actor, _, normalizer = make_actor_critic(env)
    teacher = TensorDictModule(_Controller(gain), in_keys=["observation", "desired_goal"],
                               out_keys=["action"])
    data = collect_states(env, teacher, 2000)
    normalizer.update(data)
    opt = torch.optim.Adam(actor.parameters(), lr=1e-3)
    g = torch.Generator().manual_seed(seed)
    obs, goal = data["observation"], data["desired_goal"]
    target = teacher.module(obs, goal)
    act_dim = target.shape[-1]
    for _ in range(steps):
        i = torch.randint(0, obs.shape[0], (256,), generator=g)
        pred = actor.module(obs[i], goal[i])
        loss = (pred[..., :act_dim] - target[i]).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    return actor, env


def build_policy(kind: str, task: str, seed: int):
    if kind == "random":
        env = make_env(task, seed=seed)
        actor, _, normalizer = make_actor_critic(env)
        normalizer.update(collect_states(env, actor, 256))
        return actor, env
    if kind == "clone":
        return clone_policy(task, seed)
    actor, _, _ = load_policy(kind)
    return actor, make_env(task, seed=seed)


def _cpu_ms(fn, repeats: int) -> float:
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.thread_time()
        fn()
        times.append(time.thread_time() - t0)
    return statistics.median(times) * 1e3


def frontier(actor, states, budget: dict, repeats: int, seed: int = 0) -> list[dict]:
    with torch.no_grad():
        fwd_ms = _cpu_ms(lambda: actor(states.copy()), max(repeats, 5))
    ref = VertexAttack(actor, seed=seed, **budget)
    with torch.no_grad():
        ref_ms = _cpu_ms(lambda: ref.perturb(states), 1)
        opt = ref.divergence(states)
    keep = opt > 1e-8
    rows = [dict(attack="vertex enumeration (reference)", mean_f=float(opt.mean()),
                 frac_opt=1.0, median_ratio=1.0, ms=ref_ms, x_fwd=ref_ms / fwd_ms)]
    for name, (kind, kwargs) in variants().items():
        attack = make_attack(kind, actor, seed=seed, **budget, **kwargs)
        with torch.no_grad():
            ms = _cpu_ms(lambda: attack.perturb(states), repeats)
            f = attack.divergence(states)
        rows.append(dict(attack=name, mean_f=float(f.mean()),
                         frac_opt=float(f.mean() / opt.mean()),
                         median_ratio=float((f[keep] / opt[keep]).median()),
                         ms=ms, x_fwd=ms / fwd_ms))
    return rows


def format_rows(title: str, rows: list[dict]) -> str:
    lines = [f"### {title}", "", "| attack | mean f | f / opt | median ratio | ms / batch | x fwd |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['attack']} | {r['mean_f']:.4g} | {r['frac_opt']:.3f} | "
                     f"{r['median_ratio']:.3f} | {r['ms']:.1f} | {r['x_fwd']:.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--tasks", default="Reach,Push")
    p.add_argument("--policies", default="random,clone",
                   help="comma-separated: random, clone (checkpoints: --checkpoint)")
    p.add_argument("--checkpoint", action="append", default=[],
                   help="a checkpoint.pt / state.pt, tested on --tasks' first task it matches")
    p.add_argument("--delta-m", type=float, default=None, help="default: the config's")
    p.add_argument("--delta-a", type=float, default=None, help="default: the config's")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    attack_cfg = load_config(ROOT / "recipes" / "config_rgcrl.yaml", []).attack
    args.delta_m = attack_cfg.delta_m if args.delta_m is None else args.delta_m
    args.delta_a = attack_cfg.delta_a if args.delta_a is None else args.delta_a
    budget = dict(delta_m=args.delta_m, delta_a=args.delta_a)
    results = []
    jobs = [(t, k) for t in args.tasks.split(",") for k in args.policies.split(",") if k]
    for path in args.checkpoint:
        cfg = torch.load(path, weights_only=True, map_location="cpu").get("config", {})
        jobs.append((cfg.get("env", {}).get("task", args.tasks.split(",")[0]), path))
    for task, kind in jobs:
        torch.manual_seed(args.seed)
        actor, env = build_policy(kind, task, args.seed)
        states = collect_states(env, actor, args.batch)
        rows = frontier(actor, states, budget, args.repeats, args.seed)
        title = f"{task}, policy {kind}, budget {args.delta_m}/{args.delta_a}, batch {args.batch}"
        print(format_rows(title, rows), flush=True)
        results.append(dict(task=task, policy=kind, budget=budget, rows=rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
