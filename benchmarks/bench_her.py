"""HER sample time per batch of 256 at buffer fills of 1e4, 1e5, 1e6 transitions.

    python benchmarks/bench_her.py [--repeats 200] [--threads 1]

PickAndPlace dimensions (observation 19, goals 3, action 4), 50-step episodes. The buffer is
filled with random episodes (contents do not affect the cost); each fill is timed on the same
run so the ratios are comparable. Prints a markdown table: mean / median ms per sample() call
(storage gather + HERTransform) and the ratio to the smallest fill, beside a reference: the
bare gather of the two time steps per episode that any HER sampler must read, whose growth
with the fill is the memory hierarchy's (random reads from a 220 MB storage), not the
algorithm's.
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch
from tensordict import TensorDict

from rgcrl_trl.envs import GoalReward
from rgcrl_trl.her import make_her_replay_buffer

T, OBS, GOAL, ACT = 50, 19, 3, 4


def random_episodes(n: int) -> TensorDict:
    def z(*shape, dtype=torch.float32):
        return torch.randn(n, T, *shape).to(dtype) if dtype.is_floating_point else torch.zeros(n, T, *shape, dtype=dtype)
    done = torch.zeros(n, T, 1, dtype=torch.bool)
    done[:, -1] = True
    return TensorDict({
        "observation": z(OBS), "achieved_goal": z(GOAL), "desired_goal": z(GOAL), "action": z(ACT),
        "done": z(1, dtype=torch.bool), "terminated": z(1, dtype=torch.bool), "truncated": z(1, dtype=torch.bool),
        "next": {"observation": z(OBS), "achieved_goal": z(GOAL), "desired_goal": z(GOAL),
                 "reward": z(1), "done": done, "terminated": z(1, dtype=torch.bool),
                 "truncated": done.clone(), "is_success": z(1, dtype=torch.bool)},
    }, [n, T])


def bench(fill: int, repeats: int, batch: int = 256) -> tuple[list[float], list[float]]:
    rb = make_her_replay_buffer(GoalReward(0.05), episode_length=T, buffer_transitions=10**6,
                                batch_size=batch)
    n_ep = fill // T
    chunk = 1000
    for start in range(0, n_ep, chunk):
        rb.extend(random_episodes(min(chunk, n_ep - start)))
    assert len(rb) == n_ep
    for _ in range(20):
        rb.sample()
    times, floor = [], []
    data = rb.storage._storage  # the [episodes, T] TensorDict behind the storage
    for _ in range(repeats):
        t0 = time.perf_counter()
        rb.sample()
        times.append((time.perf_counter() - t0) * 1e3)
        # reference: the least any HER sampler must read, 2 steps (transition + goal step) of
        # `batch` random episodes, gathered straight from the storage's tensordict
        t0 = time.perf_counter()
        ep = torch.randint(n_ep, (batch, 1)).expand(batch, 2)
        data[ep, torch.randint(T, (batch, 2))]
        floor.append((time.perf_counter() - t0) * 1e3)
    return times, floor


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    rows = []
    for fill in (10**4, 10**5, 10**6):
        t, floor = bench(fill, args.repeats)
        rows.append((fill, statistics.fmean(t), statistics.median(t), statistics.median(floor)))
    base, base_floor = rows[0][2], rows[0][3]
    print("| fill (transitions) | mean ms / batch 256 | median ms | median ratio to 1e4 | "
          "reference 2-step gather, median ms | its ratio to 1e4 |")
    print("| --- | --- | --- | --- | --- | --- |")
    for fill, mean, med, fl in rows:
        print(f"| {fill:.0e} | {mean:.3f} | {med:.3f} | {med / base:.2f} | {fl:.3f} | "
              f"{fl / base_floor:.2f} |")


if __name__ == "__main__":
    main()
