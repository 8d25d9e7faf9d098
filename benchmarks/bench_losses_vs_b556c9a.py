"""One learning step of today's losses against the fused steppers they replaced (b556c9a).

    python benchmarks/bench_losses_vs_b556c9a.py [--rounds 80]

Issue #16 replaced ``objectives/fused.py`` (a second copy of TD3Loss's and RGCACLoss's
equations on raw weight tensors) by the loss modules themselves. This script takes the old
``fused.py`` and ``rgcac.py`` from git (``git show b556c9a:...``, into a temporary folder)
and times, in one process and interleaved rounds (the machine is shared: GUIDE Sec. 4), one
learning step (stepper.step + SoftUpdate, PickAndPlace batch of 256, fused Adam, 1 thread)
of: the old fused TD3 stepper, today's GoalConditionedTD3Loss + TorchRL's
TD3OptimizationStepper, the old fused RGCAC stepper, today's RGCAC stepper. It prints the
median CPU ms of each and the new/old ratios. Needs the git history (a clone, not an sdist).
"""
from __future__ import annotations

import argparse
import functools
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
OLD = "b556c9a"


def old_modules(folder: Path):
    """The b556c9a fused.py and rgcac.py, importable as ``oldfused`` / ``oldrgcac``."""
    show = lambda path: subprocess.run(["git", "show", f"{OLD}:{path}"], cwd=ROOT, check=True,  # noqa: E731
                                       capture_output=True, text=True).stdout
    (folder / "oldfused.py").write_text(show("rgcrl_trl/objectives/fused.py"))
    (folder / "oldrgcac.py").write_text(show("rgcrl_trl/objectives/rgcac.py").replace(
        "from .fused import", "from oldfused import"))
    sys.path.insert(0, str(folder))
    import oldfused
    import oldrgcac
    return oldfused, oldrgcac


def main(argv=None):
    parser = argparse.ArgumentParser()
    parser.add_argument("--rounds", type=int, default=80)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    sys.path.insert(0, str(ROOT / "benchmarks"))
    from torchrl.objectives import SoftUpdate, TD3Loss
    from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

    from bench_training import synthetic_batch
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic
    from rgcrl_trl.objectives.rgcac import RGCACLoss, RGCACOptimizationStepper
    from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
    from rgcrl_trl.pipeline import trainable

    with tempfile.TemporaryDirectory() as tmp:
        oldfused, oldrgcac = old_modules(Path(tmp))
    env = make_env("PickAndPlace", seed=0)

    def build(kind):
        torch.manual_seed(0)
        actor, critic, norm = make_actor_critic(env)
        norm.update(synthetic_batch(env, 1000, seed=1))
        kw = dict(action_spec=env.full_action_spec["action"], num_qvalue_nets=2,
                  policy_noise=0.2, noise_clip=0.5)
        adam = functools.partial(torch.optim.Adam, lr=1e-3, fused=True)
        loss = {"old td3": lambda: TD3Loss(actor, critic, loss_function="l2", **kw),
                "new td3": lambda: GoalConditionedTD3Loss(actor, critic, loss_function="l2", **kw),
                "old rgcac": lambda: oldrgcac.RGCACLoss(actor, critic, beta=0.015, **kw),
                "new rgcac": lambda: RGCACLoss(actor, critic, beta=0.015, **kw)}[kind]()
        loss.make_value_estimator(gamma=0.98)
        oa, oc = adam(trainable(loss.actor_network_params)), adam(trainable(loss.qvalue_network_params))
        if kind == "old td3":
            stepper = oldfused.FusedTD3OptimizationStepper(oa, oc, policy_update_delay=2, fused=True)
        elif kind == "new td3":
            stepper = TD3OptimizationStepper(oa, oc, policy_update_delay=2)
        elif kind == "old rgcac":
            stepper = oldrgcac.RGCACOptimizationStepper(oa, oc, adam([loss.log_lambda]),
                                                        policy_update_delay=2, fused=True)
        else:
            stepper = RGCACOptimizationStepper(oa, oc, adam([loss.log_lambda]), policy_update_delay=2)

        class Trainer:  # what a stepper reads from torchrl's Trainer
            loss_module, clip_grad_norm, clip_norm, replay_buffer = loss, True, None, None

            @staticmethod
            def compute_loss(td, method=None):
                return loss(td) if method is None else getattr(loss, method)(td)
        target, batch = SoftUpdate(loss, tau=0.005), synthetic_batch(env)

        def step():
            stepper.step(Trainer, batch)
            target.step()
        return step

    kinds = ["old td3", "new td3", "old rgcac", "new rgcac"]
    steps = {k: build(k) for k in kinds}
    for k in kinds:
        for _ in range(5):
            steps[k]()
    cpu = {k: [] for k in kinds}
    for _ in range(args.rounds):
        for k in kinds:
            c = time.thread_time()
            steps[k]()
            steps[k]()   # a critic-only and a critic + actor step
            cpu[k].append((time.thread_time() - c) / 2 * 1e3)
    med = {k: statistics.median(v) for k, v in cpu.items()}
    for k in kinds:
        print(f"{k}: {med[k]:.2f} CPU ms per learning step")
    print(f"new/old TD3 {med['new td3'] / med['old td3']:.3f}, "
          f"new/old RGCAC {med['new rgcac'] / med['old rgcac']:.3f}")


if __name__ == "__main__":
    main()
