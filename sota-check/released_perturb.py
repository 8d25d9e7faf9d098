"""A copy of a released policy with its actor's weights perturbed at float32 rounding scale,
to measure how far an evaluation's outcomes depend on the last bits of the arithmetic:

    python sota-check/released_perturb.py models/Push/td3_her_s0.pt td3_s0_perturbed.pt
    python -m rgcrl_trl.evaluate td3_s0_perturbed.pt --episodes 100 --seed 123456 \
        --threads 1 --json td3_s0_perturbed.json

Each weight w of the actor's MLP becomes w * (1 + rel * z), z standard normal (seeded).
"""
import argparse

import torch


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("src")
    p.add_argument("dst")
    p.add_argument("--rel", type=float, default=1e-7, help="relative size of the perturbation")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    policy = torch.load(args.src, weights_only=True)
    g = torch.Generator().manual_seed(args.seed)
    for key, w in policy["actor"].items():
        if ".mlp." in key and w.is_floating_point():
            policy["actor"][key] = w * (1 + args.rel * torch.randn(w.shape, generator=g))
    torch.save(policy, args.dst)
    print(f"{args.dst}: {args.src} with its actor's MLP weights x (1 + {args.rel:g} z)")


if __name__ == "__main__":
    main()
