"""Collection overlapped with learning: the recipes' loops with TorchRL's ``AsyncCollector``.

``python benchmarks/bench_overlap.py [--task PickAndPlace] [--episodes 16] [--rounds 2]``

Runs each recipe's ``main()`` (TD3-HER, RGCRL) twice per round, interleaved: once as shipped
(the synchronous ``Collector``: collect an episode, then L learning steps) and once with the
collector swapped, at run time, for an ``AsyncCollector`` whose single worker process steps
the simulator while the trainer learns. Reports wall-clock env steps per second from the end
of the first episode to the end of the last (``bench_training.recipe_loop``), so the gain is
what a second free core buys. Needs 2 free cores to mean anything.

This is a measurement, not a supported mode (``docs/benchmarks.md``, "Levers";
``docs/log/benchmarks-notebook.md``, "Collection overlapped with learning"): the worker's policy gets new weights through shared memory as soon as the
trainer publishes them, so an episode can be collected by two successive policies; the input
normaliser is registered on a wrapper here so that its statistics travel with the weights;
and the run's ``state.pt`` cannot hold the worker env's goal-sampler state (the wrapper
exposes a local stand-in env to the checkpoint code), so resuming would not be exact.
"""
from __future__ import annotations

import argparse
import contextlib
import functools
import os
import statistics
import sys
import tempfile
from pathlib import Path

import torch
from tensordict.nn import TensorDictModuleBase

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_training import recipe_loop  # noqa: E402


class PolicyWithNormalizer(TensorDictModuleBase):
    """The behaviour policy with the shared input normaliser registered as a submodule, so
    that ``TensorDict.from_module`` (the collector's weight sync) includes its statistics."""

    def __init__(self, policy, normalizer):
        super().__init__()
        self.policy, self.normalizer = policy, normalizer
        self.in_keys, self.out_keys = policy.in_keys, policy.out_keys

    def forward(self, tensordict):
        return self.policy(tensordict)


@contextlib.contextmanager
def async_collection():
    """Patch ``rgcrl_trl.pipeline.make_collector`` to build an ``AsyncCollector``."""
    from torchrl.collectors import AsyncCollector

    import rgcrl_trl.pipeline as pipeline
    from rgcrl_trl.envs import make_env

    class Overlapped(AsyncCollector):
        env = None   # a local stand-in for the checkpoint code (see the module docstring)

    def make_collector(cfg, env, policy, normalizer=None):
        actor = policy[0]
        normalizer = actor.module.__dict__.get("normalizer")
        wrapped = PolicyWithNormalizer(policy, normalizer) if normalizer is not None else policy
        collector = Overlapped(
            functools.partial(make_env, cfg.env.task, seed=cfg.env.seed,
                              max_episode_steps=cfg.env.episode_steps),
            wrapped, frames_per_batch=cfg.env.episode_steps,
            total_frames=pipeline.total_frames(cfg), update_at_each_batch=True, num_threads=1)
        collector.env = env
        return collector

    saved = pipeline.make_collector
    pipeline.make_collector = make_collector
    try:
        yield
    finally:
        pipeline.make_collector = saved


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="PickAndPlace")
    p.add_argument("--episodes", type=int, default=16, help="episodes per loop (>= 2)")
    p.add_argument("--rounds", type=int, default=2, help="interleaved repetitions")
    args = p.parse_args()
    if args.episodes < 2 or args.rounds < 1:
        p.error("--episodes must be >= 2 and --rounds >= 1")
    torch.set_num_threads(1)
    print(f"bench_overlap: {args.task}, {args.episodes} episodes x {args.rounds} rounds, "
          f"loadavg {os.getloadavg()}", flush=True)
    rates: dict[tuple[str, str], list[float]] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for recipe in ("td3_her", "rgcrl"):
                for mode in ("sync", "async"):
                    ctx = async_collection() if mode == "async" else contextlib.nullcontext()
                    with ctx:
                        out = recipe_loop(recipe, args.task, args.episodes,
                                          str(Path(tmp) / f"{mode}{r}"))
                    rates.setdefault((recipe, mode), []).append(out["steps_per_s"])
                    print(f"  round {r} {recipe} {mode}: {out['steps_per_s']:.1f} env steps/s",
                          flush=True)
    print("\n| recipe | collector | env steps/s (wall, median) | x synchronous |")
    print("| --- | --- | --- | --- |")
    for recipe in ("td3_her", "rgcrl"):
        base = statistics.median(rates[(recipe, "sync")])
        for mode in ("sync", "async"):
            v = statistics.median(rates[(recipe, mode)])
            print(f"| {recipe} | {mode} | {v:.1f} | {v / base:.2f} |")
    print(f"\nloadavg at the end: {os.getloadavg()}")


if __name__ == "__main__":
    main()
