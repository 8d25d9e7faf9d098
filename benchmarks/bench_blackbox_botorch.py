"""Cost of the black-box attack's botorch option (``attack.blackbox_surrogate=botorch``)
against the default closed-form GP, in one process (docs/attacks.md, botorch).

    python benchmarks/bench_blackbox_botorch.py [--repeats 15] [--batch 256]

A batch of 256 PickAndPlace states (a random-init ``make_actor_critic`` policy, its normaliser
fitted on its own rollout), Algorithm 1 at its defaults (I = 10, C = 16 vertices), three
surrogates in the same loop: the closed-form GP (default), ``surrogate="botorch"`` (a
``SingleTaskGP`` batched over the states with ``UpperConfidenceBound``), and the same with
``qLogExpectedImprovement`` (Monte-Carlo, another acquisition plugged in). Printed: median
ms per attack call over interleaved repeats (thread CPU time and wall time, one torch
thread), each as a ratio to the default measured in the same repeats, and how many states
get the default's pick.

What it does not do: it does not time hyper-parameter fitting (no variant fits).
"""
from __future__ import annotations

import argparse
import statistics
import time
import warnings

import torch
from botorch.acquisition import qLogExpectedImprovement

from rgcrl_trl.attacks import BlackBoxAttack
from rgcrl_trl.attacks.measure import collect_states
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic


def q_log_ei(model, y):
    return qLogExpectedImprovement(model, best_f=y.max(-1).values)


def timed(fn):
    w, c = time.perf_counter(), time.thread_time()
    fn()
    return time.thread_time() - c, time.perf_counter() - w


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--batch", type=int, default=256)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    torch.manual_seed(0)
    env = make_env("PickAndPlace", seed=0)
    actor, _, normalizer = make_actor_critic(env)
    states = collect_states(env, actor, args.batch)
    normalizer.update(states)
    attacks = {
        "closed form, UCB (default)": BlackBoxAttack(actor, seed=0),
        "botorch SingleTaskGP, UpperConfidenceBound": BlackBoxAttack(actor, seed=0,
                                                                      surrogate="botorch"),
        "botorch SingleTaskGP, qLogExpectedImprovement": BlackBoxAttack(
            actor, seed=0, surrogate="botorch", acquisition=q_log_ei),
    }
    with torch.no_grad():
        deltas = {}
        for name, attack in attacks.items():       # warm-up, and the picks of seed 0
            attack.perturb(states)
            deltas[name] = attack.last_delta
        cpu = {k: [] for k in attacks}
        wall = {k: [] for k in attacks}
        for _ in range(args.repeats):              # interleaved
            for name, attack in attacks.items():
                c, w = timed(lambda: attack.perturb(states))
                cpu[name].append(c)
                wall[name].append(w)
    base = next(iter(attacks))
    print(f"PickAndPlace, {args.batch} states, I={attacks[base].iterations}, "
          f"C={attacks[base].n_candidates}, 1 thread, {args.repeats} interleaved repeats")
    print("| surrogate, acquisition | CPU ms / call (median) | x default | wall ms / call "
          "(median) | x default | default's pick |")
    print("| --- | --- | --- | --- | --- | --- |")
    c0, w0 = statistics.median(cpu[base]) * 1e3, statistics.median(wall[base]) * 1e3
    for name in attacks:
        c, w = statistics.median(cpu[name]) * 1e3, statistics.median(wall[name]) * 1e3
        same = int((deltas[name] == deltas[base]).all(-1).sum())
        print(f"| {name} | {c:.1f} | {c / c0:.2f} | {w:.1f} | {w / w0:.2f} | "
              f"{same} / {len(deltas[base])} |")


if __name__ == "__main__":
    main()
