"""Calibrate the attack budget: TD3-HER's Reach robustness under the mixed attack vs delta.

    python benchmarks/calibrate_budget.py runs/sota_td3_her_Reach_s0/checkpoint.pt \
        --deltas 0.005 0.01 0.02 0.05 --ratio 1.0 --episodes 20

For each delta, delta_a = delta and delta_m = ratio * delta; evaluates the checkpoint's policy
for ``episodes`` episodes under the mixed attack of ``recipes/config_rgcrl.yaml`` (same
steps, omega, ...) and prints success rate and robustness (mean over steps of Eq. 4). The
paper's TD3-HER Reach robustness is 0.095 +- 0.058 (Table II).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from rgcrl_trl.config import load_config
from rgcrl_trl.envs import make_env
from rgcrl_trl.evaluate import evaluate_under_attack, load_policy
from rgcrl_trl.attacks.config import make_mixed_attack

ROOT = Path(__file__).resolve().parents[1]


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("checkpoints", nargs="+")
    parser.add_argument("--deltas", type=float, nargs="+", default=[0.005, 0.01, 0.02, 0.05])
    parser.add_argument("--ratio", type=float, default=1.0, help="delta_m / delta_a")
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--seed", type=int, default=2024)
    args = parser.parse_args()
    torch.set_num_threads(1)
    attack_cfg = load_config(ROOT / "recipes" / "config_rgcrl.yaml", []).attack
    print("| delta_a | delta_m | checkpoint | success | robustness (mean +- std over episodes) | s |")
    print("| --- | --- | --- | --- | --- | --- |")
    rows = []
    for delta in args.deltas:
        attack_cfg.delta_a, attack_cfg.delta_m = delta, args.ratio * delta
        for ckpt in args.checkpoints:
            actor, _, cfg = load_policy(ckpt)
            env = make_env(cfg["env"]["task"], seed=args.seed)
            attack = make_mixed_attack(attack_cfg, actor, seed=args.seed)
            t0 = time.time()
            r = evaluate_under_attack(env, actor, attack, args.episodes)
            rows.append({"delta_a": delta, "delta_m": args.ratio * delta, "checkpoint": ckpt, **r})
            print(f"| {delta:g} | {args.ratio * delta:g} | {ckpt} | {r['success_rate']:.3f} | "
                  f"{r['robustness']:.4f} +- {r['robustness_std']:.4f} | {time.time() - t0:.0f} |",
                  flush=True)
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
