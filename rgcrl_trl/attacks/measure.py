"""Strength and cost of every attack on one policy: mean ``f`` (Eq. 4) and time per batch.

``python -m rgcrl_trl.attacks.measure --random-policy --task Reach`` (or ``--checkpoint PATH``)
rolls the policy out in the env to collect a batch of
``--batch`` (256) states, runs each attack on that batch (after one warm-up call) and prints,
per attack, the mean and std of ``f`` over the batch (of the last call), the mean wall time
per batch over ``--repeats`` calls (at least 20 for ``mixed``), that time as a ratio to one
batched policy forward pass measured in the same process (the number that does not depend
on the machine's load), and the number of batched policy calls of one attack call.

With ``--random-policy`` the actor is freshly initialised and its normaliser is fitted on
the collected states (so raw budgets meet a realistic input scale); the numbers then say
more about cost than about strength.

What it does not do: it does not evaluate success rates (that is the evaluation protocol of
Fig. 4, in ``rgcrl_trl.evaluate``) and it attacks states of the clean policy's own rollout.
"""
from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase

from rgcrl_trl.policy_loading import load_agent

from .base import Attack
from .factory import make_attack
from .mixed import MixedAttack

__all__ = ["collect_states", "default_attacks", "measure_attacks", "main"]


@torch.no_grad()
def collect_states(env, policy, n: int = 256) -> TensorDictBase:
    """``n`` consecutive states of the policy's own rollout (episodes auto-reset)."""
    rollout = env.rollout(n, policy, break_when_any_done=False)
    return rollout[:n].select(*policy.in_keys).clone()


def default_attacks(actor, critic=None, normalizer=None, *, delta_m: float = 0.05,
                    delta_a: float = 0.01, eps: float = 0.1, iterations: int = 10,
                    seed: int = 0) -> dict[str, Attack]:
    """Every attack of the zoo with its defaults, plus a few labelled variants."""
    budget = dict(delta_m=delta_m, delta_a=delta_a)
    attacks = {
        "random": make_attack("random", actor, seed=seed, **budget),
        "gaussian": make_attack("gaussian", actor, seed=seed, **budget),
        f"random-search(n={iterations})": make_attack("random", actor, seed=seed,
                                                      n_samples=iterations, **budget),
        "whitebox": make_attack("whitebox", actor, seed=seed, **budget),
        "whitebox[paper step]": make_attack("whitebox", actor, seed=seed, step_rule="paper",
                                            **budget),
        "whitebox[proj. every step, 1.0]": make_attack(
            "whitebox", actor, seed=seed, project_every_step=True, step_size=1.0, **budget),
        f"blackbox(I={iterations})": make_attack("blackbox", actor, seed=seed,
                                                 iterations=iterations, **budget),
        "mixed": make_attack("mixed", actor, seed=seed, blackbox=dict(iterations=iterations),
                             **budget),
    }
    if normalizer is not None:
        attacks[f"pgd(eps={eps} std)"] = make_attack("pgd", actor, seed=seed, std=normalizer,
                                                     eps=eps)
    if critic is not None:
        attacks["critic"] = make_attack("critic", actor, seed=seed, critic=critic, **budget)
    return attacks


def _policy_forward_ms(policy, states, repeats: int) -> float:
    times = []
    with torch.no_grad():
        for _ in range(repeats + 1):
            t0 = time.perf_counter()
            policy(states.copy())
            times.append(time.perf_counter() - t0)
    return statistics.median(times[1:]) * 1e3


def measure_attacks(attacks: Mapping[str, Attack], states: TensorDictBase, *,
                    repeats: int = 5) -> list[dict]:
    """One row per attack: mean/std ``f``, mean ms per batch, ratio to a policy forward.

    Times are means over ``repeats`` calls (at least 20 for a mixed attack, whose cost depends
    on the draw); ``policy_calls`` is the mean number of batched policy evaluations per call.
    """
    policy = next(iter(attacks.values())).policy
    fwd_ms = _policy_forward_ms(policy, states, max(repeats, 5))
    rows = []
    for name, attack in attacks.items():
        with torch.no_grad():
            attack.perturb(states)  # warm-up (lazy init, caches)
            times = []
            calls0 = attack.n_policy_calls
            n_rep = max(repeats, 20) if isinstance(attack, MixedAttack) else repeats
            for _ in range(n_rep):
                t0 = time.perf_counter()
                perturbed = attack.perturb(states)
                times.append(time.perf_counter() - t0)
            calls = (attack.n_policy_calls - calls0) / n_rep
            f = attack.divergence(states, perturbed)
        ms = statistics.mean(times) * 1e3
        rows.append(dict(attack=name, mean_f=float(f.mean()), std_f=float(f.std()),
                         ms_per_batch=ms, x_policy_forward=ms / fwd_ms,
                         policy_calls=calls, batch=int(states.numel())))
    return rows


def format_table(rows: list[dict]) -> str:
    head = (f"| {'attack':34s} | mean f  | std f   | ms/batch | x fwd  | policy calls |\n"
            f"|{'-' * 36}|---------|---------|----------|--------|--------------|")
    lines = [head]
    for r in rows:
        lines.append(f"| {r['attack']:34s} | {r['mean_f']:.4f}  | {r['std_f']:.4f}  | "
                     f"{r['ms_per_batch']:8.1f} | {r['x_policy_forward']:6.0f} | "
                     f"{r['policy_calls']:12.0f} |")
    return "\n".join(lines)


def main(argv=None) -> list[dict]:
    p = argparse.ArgumentParser(prog="python -m rgcrl_trl.attacks.measure",
                                description=__doc__.split("\n")[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="recipe checkpoint (rgcrl_trl.policy_loading.load_agent)")
    src.add_argument("--random-policy", action="store_true",
                     help="freshly initialised actor/critic, normaliser fitted on the states")
    p.add_argument("--task", default="Reach")
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--delta-m", type=float, default=0.05, help="multiplicative L1 budget")
    p.add_argument("--delta-a", type=float, default=0.01, help="additive L1 budget (raw units)")
    p.add_argument("--eps", type=float, default=0.1, help="PGD L-inf bound, normaliser std units")
    p.add_argument("--iterations", type=int, default=10, help="black-box queries I")
    p.add_argument("--repeats", type=int, default=5, help="timed calls (mixed: at least 20)")
    p.add_argument("--threads", type=int, default=1, help="torch.set_num_threads")
    p.add_argument("--json", help="also write the rows to this file")
    args = p.parse_args(argv)

    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic

    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    env = make_env(args.task, seed=args.seed)
    if args.checkpoint:
        actor, critic, normalizer, _ = load_agent(args.checkpoint)
        states = collect_states(env, actor, args.batch)
    else:
        actor, critic, normalizer = make_actor_critic(env)
        states = collect_states(env, actor, args.batch)
        if normalizer is not None:
            normalizer.update(states)
    attacks = default_attacks(actor, critic, normalizer, delta_m=args.delta_m,
                              delta_a=args.delta_a, eps=args.eps,
                              iterations=args.iterations, seed=args.seed)
    rows = measure_attacks(attacks, states, repeats=args.repeats)
    print(f"task={args.task} batch={states.numel()} delta_m={args.delta_m} "
          f"delta_a={args.delta_a} eps={args.eps} threads={args.threads} "
          f"policy={'random' if args.random_policy else args.checkpoint}")
    print(format_table(rows))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(rows, fh, indent=1)
    return rows


if __name__ == "__main__":
    main()
