"""The non-finite guard's gradient check: per-parameter scan against one fused norm.

    python benchmarks/bench_guard.py [--repeats 300]

``NonFiniteGuard`` checks every gradient before each optimiser step. A plain check runs
``torch.isfinite(p.grad).all()`` on every parameter; ``safety._first_nonfinite_grad``
takes one ``torch.nn.utils.get_total_norm`` over all of them and scans per parameter only
when that norm is not finite. This times both, in one process, on the gradients of one TD3
learning step on PickAndPlace (twin critics and actor of the recipes, batch 256, 1 thread),
and one learning step itself as the yardstick. Medians of CPU ms.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))


def per_parameter(optimizer) -> bool:
    """The check as it was: every parameter's gradient scanned."""
    return all(torch.isfinite(p.grad).all() for g in optimizer.param_groups
               for p in g["params"] if p.grad is not None)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=300)
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    from bench_training import build_update
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.safety import _first_nonfinite_grad

    env = make_env("PickAndPlace", seed=0)
    step = build_update(env, "td3", "fused adam")
    stepper = next(c.cell_contents for c in step.__closure__
                   if type(c.cell_contents).__name__ == "TD3OptimizationStepper")
    stepper.zero_grad_set_to_none = False      # keep the gradients after the step
    for _ in range(4):
        step()
    critic, actor = stepper.optimizer_critic, stepper.optimizer_actor

    def timed(fn, n):
        out = []
        for _ in range(7):
            c = time.process_time()
            for _ in range(n):
                fn()
            out.append((time.process_time() - c) / n * 1e3)
        return statistics.median(out)

    t_step = timed(step, max(args.repeats // 10, 5))
    ms = {(name, kind): timed(lambda: fn(o), args.repeats)
          for name, o in (("critic", critic), ("actor", actor))
          for kind, fn in (("per-parameter", per_parameter),
                           ("fused norm", lambda o: _first_nonfinite_grad(o, {})))}
    for (name, kind), v in ms.items():
        print(f"{name} optimiser, {kind}: {v:.3f} ms")
    # per learning step: the critic's check every step, the actor's every 2nd (policy delay)
    old = ms["critic", "per-parameter"] + ms["actor", "per-parameter"] / 2
    new = ms["critic", "fused norm"] + ms["actor", "fused norm"] / 2
    print(f"per learning step: {old:.3f} -> {new:.3f} ms ({old / new:.1f}x), "
          f"{(old - new) / t_step * 100:.1f} % of one learning step ({t_step:.2f} ms)")


if __name__ == "__main__":
    main()
