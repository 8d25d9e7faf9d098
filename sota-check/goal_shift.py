"""Where RGCRL's constraint is enforced vs where it is tested (the Push finding of docs/results.md).

    python sota-check/goal_shift.py models/Push/rgcrl_s0.pt models/Push/td3_her_s0.pt [--episodes 8]

For each released policy: ``--episodes`` clean episodes of its own (env seed ``--env-seed``),
then f (Eq. 4) under the Table II white-box (vertex rule, J = 1, 2 starts, the recipes'
budget) on every state of them, three times: with the episode's desired goal (what the test
measures), with a HER "future" goal (the achieved goal of a uniformly drawn later step, as
the replay relabels 80 % of the training batches), and with the episode's final achieved
goal. RGCAC's dual step (Eq. 26) bounds the mean f over the replayed, mostly relabelled
batches; if f is much smaller under relabelled goals, the bound does not carry over to the
test episodes.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from tensordict import TensorDict

ROOT = Path(__file__).resolve().parents[1]


def goal_shift(path: str, episodes: int, env_seed: int, seed: int = 0) -> dict[str, torch.Tensor]:
    from rgcrl_trl.attacks import make_attack
    from rgcrl_trl.policy_loading import load_policy
    from rgcrl_trl.config import load_config
    from rgcrl_trl.envs import make_env

    actor, _, cfg = load_policy(path)
    budget = load_config(ROOT / "recipes" / "config_rgcrl.yaml", []).attack
    env = make_env(cfg["env"]["task"], seed=env_seed)
    T = int(cfg["env"]["episode_steps"])
    g = torch.Generator().manual_seed(seed)
    out: dict[str, list] = {"desired goal": [], "HER future goal": [], "final achieved goal": []}
    wb = make_attack("whitebox", actor, seed=seed, delta_m=budget.delta_m, delta_a=budget.delta_a,
                     steps=budget.whitebox_steps, restarts=budget.whitebox_restarts)
    for _ in range(episodes):
        ep = env.rollout(T, actor, break_when_any_done=False)
        n = ep.shape[0]
        t = torch.arange(n)
        future = t + (torch.rand(n, generator=g) * (n - t)).long()      # uniform in [t, n)
        achieved = ep["next", "achieved_goal"]
        for name, goal in (("desired goal", ep["desired_goal"]),
                           ("HER future goal", achieved[future]),
                           ("final achieved goal", achieved[-1].expand_as(ep["desired_goal"]))):
            td = TensorDict(observation=ep["observation"], desired_goal=goal, batch_size=[n])
            with torch.no_grad():
                out[name].append(wb.divergence(td))
    return {k: torch.cat(v) for k, v in out.items()}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("policies", nargs="+")
    p.add_argument("--episodes", type=int, default=8)
    p.add_argument("--env-seed", type=int, default=7)
    args = p.parse_args(argv)
    if args.episodes < 1:
        p.error(f"--episodes must be >= 1, got {args.episodes}")
    torch.set_num_threads(1)
    print("| policy | goal | states | mean f | median f |\n| --- | --- | --- | --- | --- |")
    for path in args.policies:
        torch.manual_seed(0)
        for name, f in goal_shift(path, args.episodes, args.env_seed).items():
            print(f"| {Path(path).parent.name}/{Path(path).stem} | {name} | {f.numel()} | "
                  f"{float(f.mean()):.4f} | {float(f.median()):.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
