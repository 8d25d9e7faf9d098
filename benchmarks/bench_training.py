"""Training-speed table (docs/benchmarks.md): every figure a ratio taken in one run, on one machine.

    python benchmarks/bench_training.py            # full table (~10 min on a shared 2-core box)
    python benchmarks/bench_training.py --short    # quick check (~3-5 min; loops of 10 episodes)
    python benchmarks/bench_training.py --only update her --json out.json

Sections (each prints one markdown table; ``--only`` picks some):

``sim``      raw simulator rate, random actions, gymnasium env and the TorchRL wrapper;
``matmul``   this machine's sgemm rate (the denominator of every floating-point floor);
``update``   one learning step (critic + 1/2 actor + optimisers + target update) on a
             PickAndPlace batch of 256, its matmul FLOPs (``FlopCounterMode``) and its
             floor = FLOPs / sgemm rate; TorchRL's TD3 beside the recipes' losses;
``her``      HER sample time per batch of 256 at fills of 1e4, 1e5, 1e6 transitions, the
             whole-episode Transform path beside the two-step gather;
``attacks``  white-box, black-box and mixed attack time per batch of 256 states;
``loops``    TD3-HER, RGCRL (the recipes as wired) and SB3 TD3 + ``HerReplayBuffer`` at equal
             settings, env steps/s of the training loop, CPU-seconds per env step, and the
             projected time of the paper's full PickAndPlace run (2e6 env steps, L = 50);
``memory``   peak resident memory of a process holding a full 1e6-transition PickAndPlace
             HER buffer (one real episode's keys, replicated), in a subprocess;
``compile``  (opt-in) ``torch.compile`` of the critic loss: compile time, and its CPU
             time against the same code run eagerly.

Speeds are ratios against a baseline measured in the same run (on a shared machine an
absolute time moves with the load; a ratio taken in one run does much less). ``--threads`` (default 1) is torch's thread count everywhere. CPU seconds
(``time.process_time``) are given beside wall time: on a shared machine they are the better
estimate of what a run costs on a quiet one.

What it does not do: it does not train to convergence (speed only) and it does not assert
any target; the table says which are met.
"""
from __future__ import annotations

import argparse
import functools
import importlib.util
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).resolve().parent))
TASKS = ("Reach", "Push", "PickAndPlace")
T = 50
FULL_RUN_STEPS = 800 * 50 * 50      # paper: PickAndPlace, 800 epochs x 50 episodes x 50 steps
FULL_RUN_BUDGET_MIN = 150
BATCH = 256


# --------------------------------------------------------------------------- helpers
def md_table(title: str, head: list[str], rows: list[list]) -> str:
    def fmt(v):
        if isinstance(v, float):
            return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"
        return str(v)
    lines = [f"### {title}", "", "| " + " | ".join(head) + " |",
             "| " + " | ".join("---" for _ in head) + " |"]
    lines += ["| " + " | ".join(fmt(v) for v in r) + " |" for r in rows]
    return "\n".join(lines)


def timed(fn, repeats: int, warmup: int = 1) -> tuple[list[float], list[float]]:
    """``(wall, cpu)`` seconds of ``repeats`` calls of ``fn`` after ``warmup`` calls.

    CPU time is this thread's (``time.thread_time``; torch runs its ops in the calling thread
    at 1 thread): unlike wall time it does not count the time the scheduler gave to the
    machine's other processes.
    """
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        c0, t0 = time.thread_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.thread_time() - c0)
    return wall, cpu


def load_recipe(name: str):
    spec = importlib.util.spec_from_file_location(f"recipe_{name}", ROOT / "recipes" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


# --------------------------------------------------------------------------- matmul rate
def matmul_rate(n: int = 1024, repeats: int = 10) -> dict:
    """sgemm GFLOP/s of an n x n x n product and of the update's own 256 x 256 x 256 shape."""
    out = {}
    for m in (n, BATCH):
        a, b = torch.randn(m, m), torch.randn(m, m)
        reps = repeats if m == n else repeats * 50
        wall, cpu = timed(lambda: torch.mm(a, b), reps, warmup=3)
        out[m] = 2 * m ** 3 / min(statistics.median(wall), statistics.median(cpu)) / 1e9
    return {"gflops_peak": max(out.values()), "gflops_1024": out[n], "gflops_256": out[BATCH]}


# --------------------------------------------------------------------------- simulator
def sim_rates(steps: int) -> list[dict]:
    import gymnasium as gym
    from rgcrl_trl.envs import _quiet_c_stdout, make_env, resolve_task

    rows = []
    for task in TASKS:
        with _quiet_c_stdout():
            genv = gym.make(resolve_task(task), max_episode_steps=T)
        genv.reset(seed=0)
        genv.action_space.seed(0)
        c0, t0 = time.process_time(), time.perf_counter()
        for _ in range(steps):
            _, _, term, trunc, _ = genv.step(genv.action_space.sample())
            if term or trunc:
                genv.reset()
        raw, raw_cpu = steps / (time.perf_counter() - t0), (time.process_time() - c0) / steps
        genv.close()
        env = make_env(task, seed=0)
        env.rollout(T, break_when_any_done=False)  # warm-up
        c0, t0 = time.process_time(), time.perf_counter()
        env.rollout(steps, break_when_any_done=False)
        wrapped, wrapped_cpu = steps / (time.perf_counter() - t0), (time.process_time() - c0) / steps
        env.close()
        rows.append({"task": task, "raw_steps_per_s": raw, "raw_cpu_ms": raw_cpu * 1e3,
                     "torchrl_steps_per_s": wrapped, "torchrl_cpu_ms": wrapped_cpu * 1e3})
    return rows


# --------------------------------------------------------------------------- one update
def synthetic_batch(env, n: int = BATCH, seed: int = 0):
    """A batch with the keys and shapes of a HER-relabelled PickAndPlace sample."""
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    o = env.observation_spec["observation"].shape[-1]
    gd = env.observation_spec["desired_goal"].shape[-1]
    a = env.full_action_spec["action"].shape[-1]
    r = lambda *s: torch.randn(n, *s, generator=g)  # noqa: E731
    obs = r(o)
    return TensorDict({
        "observation": obs, "desired_goal": r(gd), "achieved_goal": r(gd),
        "action": torch.rand(n, a, generator=g) * 2 - 1,
        "observation_perturbed": obs + 0.002 * r(o),
        "next": {"observation": r(o), "desired_goal": r(gd), "achieved_goal": r(gd),
                 "reward": -torch.ones(n, 1), "done": torch.zeros(n, 1, dtype=torch.bool),
                 "terminated": torch.zeros(n, 1, dtype=torch.bool)},
    }, [n])


def stepper_host(loss):
    """The part of torchrl's Trainer that a stepper reads, for timing a stepper alone."""
    class _Trainer:
        loss_module = loss
        clip_grad_norm, clip_norm, replay_buffer = True, None, None

        @staticmethod
        def compute_loss(td, method=None):
            return loss(td) if method is None else getattr(loss, method)(td)
    return _Trainer


def build_update(env, method: str, variant: str):
    """``step_fn``: one learning step (stepper.step + the target update) as the recipes do."""
    from torchrl.objectives import SoftUpdate, TD3Loss
    from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

    from rgcrl_trl.models import make_actor_critic
    from rgcrl_trl.objectives.rgcac import RGCACLoss, RGCACOptimizationStepper
    from rgcrl_trl.objectives.target_update import PolyakUpdate
    from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
    from rgcrl_trl.pipeline import trainable

    torch.manual_seed(0)
    actor, critic, normalizer = make_actor_critic(env)
    normalizer.update(synthetic_batch(env, 1000, seed=1))
    spec = env.full_action_spec["action"]
    adam = functools.partial(torch.optim.Adam, lr=1e-3)
    if "fused adam" in variant.lower():   # the variant names say "fused Adam"
        adam = functools.partial(torch.optim.Adam, lr=1e-3, fused=True)
    kw = dict(action_spec=spec, num_qvalue_nets=2, policy_noise=0.2, noise_clip=0.5)
    if method == "td3":
        td3 = TD3Loss if variant.startswith("torchrl") else GoalConditionedTD3Loss
        loss = td3(actor, critic, loss_function="l2", **kw)
    else:
        loss = RGCACLoss(actor, critic, beta=0.015, **kw)
    loss.make_value_estimator(gamma=0.98)
    soft = variant.startswith("torchrl") or "SoftUpdate" in variant    # TorchRL as it ships
    target = (SoftUpdate if soft else PolyakUpdate)(loss, tau=0.005)
    oa, oc = adam(trainable(loss.actor_network_params)), adam(trainable(loss.qvalue_network_params))
    if method == "td3":
        stepper = TD3OptimizationStepper(oa, oc, policy_update_delay=2)
    else:
        stepper = RGCACOptimizationStepper(oa, oc, adam([loss.log_lambda]), policy_update_delay=2)

    _Trainer = stepper_host(loss)

    batch = synthetic_batch(env)

    def step():
        stepper.step(_Trainer, batch)
        target.step()
    return step


def update_variants() -> list[tuple[str, str]]:
    """The baseline (TorchRL's TD3 as it ships), the TD3-HER step with TorchRL's SoftUpdate
    (the PolyakUpdate lever), and the two recipes' learning steps."""
    return [("td3", "torchrl TD3Loss + TD3OptimizationStepper"),
            ("td3", "GoalConditionedTD3Loss + fused Adam, TorchRL SoftUpdate (no PolyakUpdate)"),
            ("td3", "GoalConditionedTD3Loss + fused Adam (TD3-HER recipe)"),
            ("rgcac", "RGCACLoss + RGCACOptimizationStepper + fused Adam (RGCRL recipe)")]


def count_update_flops(step) -> float:
    """Matmul FLOPs of one learning step, averaged over a critic-only and a critic+actor step."""
    from torch.utils.flop_counter import FlopCounterMode

    counter = FlopCounterMode(display=False)
    with counter:
        step()
        step()
    return counter.get_total_flops() / 2


def update_times(env, repeats: int, rate: float) -> list[dict]:
    rows = []
    steps = {v: build_update(env, m, v) for m, v in update_variants()}
    flops = {}
    for v, step in steps.items():
        for _ in range(4):
            step()  # warm-up (lazy init, allocator)
        flops[v] = count_update_flops(step)
    wall, cpu = {v: [] for v in steps}, {v: [] for v in steps}
    for _ in range(repeats):           # interleaved rounds: the load changes over time
        for v, step in steps.items():
            c0, t0 = time.thread_time(), time.perf_counter()
            step()
            step()                     # a pair = one critic-only + one critic+actor step
            wall[v].append((time.perf_counter() - t0) / 2)
            cpu[v].append((time.thread_time() - c0) / 2)
    base = statistics.median(cpu[next(iter(steps))])
    for (m, v) in update_variants():
        ms = statistics.median(cpu[v]) * 1e3
        floor_ms = flops[v] / (rate * 1e9) * 1e3
        rows.append({"method": m, "variant": v, "ms": ms,
                     "wall_ms": statistics.median(wall[v]) * 1e3, "gflop": flops[v] / 1e9,
                     "floor_ms": floor_ms, "x_floor": ms / floor_ms,
                     "x_td3_torchrl": ms / (base * 1e3)})
    return rows


def compile_lever(env, repeats: int) -> dict:
    """torch.compile of the critic loss (``GoalConditionedTD3Loss.value_loss``, forward +
    backward, the most frequent part of a learning step): compile time and CPU ms against the
    same code run eagerly."""
    from rgcrl_trl.models import make_actor_critic
    from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss

    torch.manual_seed(0)
    actor, critic, normalizer = make_actor_critic(env)
    normalizer.update(synthetic_batch(env, 1000, seed=1))
    loss = GoalConditionedTD3Loss(actor, critic, action_spec=env.full_action_spec["action"],
                                  num_qvalue_nets=2, loss_function="l2")
    loss.make_value_estimator(gamma=0.98)
    batch = synthetic_batch(env)

    def critic_loss():
        return loss.value_loss(batch)[0]
    compiled = torch.compile(critic_loss, dynamic=False)

    def run(fn):
        def go():
            fn().backward()
            for p in loss.qvalue_network_params.values(True, True):
                p.grad = None
        return go
    t0 = time.perf_counter()
    run(compiled)()
    compile_s = time.perf_counter() - t0
    eager = statistics.median(timed(run(critic_loss), repeats, warmup=5)[1]) * 1e3
    comp = statistics.median(timed(run(compiled), repeats, warmup=5)[1]) * 1e3
    return {"compile_s": compile_s, "eager_ms": eager, "compiled_ms": comp}


# --------------------------------------------------------------------------- learner cost
LEARNER_BATCHES = (256, 512, 1024, 2048)
SAMPLES_PER_ENV_STEP = BATCH * 50 / T   # the paper settings: batch 256, L = 50 per 50 steps


def build_learning_step(task: str, method: str, batch: int, fill: int = 10**4):
    """``step()``: one learning step as the recipes run it: a HER sample of ``batch`` from a
    buffer of ``fill`` random transitions, the loss-side mixed attack (RGCRL, on actor
    steps), the stepper (critic, actor every second step, dual) and the target update.
    Built from the recipe's own config and factories (``config_<method>.yaml``)."""
    from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

    from bench_her import random_episodes
    from rgcrl_trl.attacks.config import attack_from_config
    from rgcrl_trl.config import load_config
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.objectives.rgcac import RGCACLoss, RGCACOptimizationStepper
    from rgcrl_trl.objectives.target_update import PolyakUpdate
    from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
    from rgcrl_trl.pipeline import make_agent, make_buffer, make_td3_optimizers, td3_loss_kwargs

    name = "rgcrl" if method == "RGCRL" else "td3_her"
    cfg = load_config(ROOT / "recipes" / f"config_{name}.yaml",
                      [f"env.task={task}", f"replay.batch_size={batch}"])
    torch.manual_seed(0)
    env = make_env(task, seed=0)
    actor, critic, normalizer, _ = make_agent(cfg, env)
    buffer = make_buffer(cfg, env)
    episodes = random_episodes(fill // T)
    if task != "PickAndPlace":
        raise ValueError("build_learning_step: random episodes have PickAndPlace's dimensions")
    buffer.extend(episodes)
    normalizer.update(episodes.reshape(-1))
    if name == "rgcrl":
        loss = RGCACLoss(actor, critic, **td3_loss_kwargs(cfg, env), beta=cfg.rgcac.beta)
        attack = attack_from_config(cfg.rgcac.train_attack, actor, cfg.attack, seed=0,
                                    normalizer=normalizer,
                                    out_key=loss.tensor_keys.perturbed_observation)
    else:
        loss = GoalConditionedTD3Loss(actor, critic, loss_function="l2", **td3_loss_kwargs(cfg, env))
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    target = PolyakUpdate(loss, tau=cfg.optim.tau)
    oa, oc = make_td3_optimizers(cfg, loss)
    if name == "rgcrl":
        stepper = RGCACOptimizationStepper(
            oa, oc, torch.optim.Adam([loss.log_lambda], lr=cfg.rgcac.lr_lambda, fused=True),
            attack=attack, policy_update_delay=cfg.optim.policy_delay)
    else:
        stepper = TD3OptimizationStepper(oa, oc, policy_update_delay=cfg.optim.policy_delay)

    _Trainer = stepper_host(loss)

    def learn(sample):
        stepper.step(_Trainer, sample)
        target.step()

    def step(learn=learn):
        learn(buffer.sample())
    step.learn, step.sample = learn, buffer.sample
    return step


def learner_costs(task: str, repeats: int) -> list[dict]:
    """CPU ms per learning step (sample + attack + update + target) at each batch size, per
    gradient sample, and per env step with ``L`` scaled so that the gradient samples per env
    step stay the paper's 256 (``L = 12800 / batch``, rounded to the nearest int)."""
    rows = []
    for method in ("TD3-HER", "RGCRL"):
        steps = {b: build_learning_step(task, method, b) for b in LEARNER_BATCHES}
        for step in steps.values():
            for _ in range(4):
                step()
        cpu = {b: [] for b in steps}
        for _ in range(repeats):       # interleaved rounds: the load changes over time
            for b, step in steps.items():
                c0 = time.thread_time()
                step()
                step()                 # a pair: one critic-only, one critic + actor step
                cpu[b].append((time.thread_time() - c0) / 2)
        for b in steps:
            ms = statistics.median(cpu[b]) * 1e3
            L = max(1, round(SAMPLES_PER_ENV_STEP * T / b))
            rows.append({"method": method, "batch": b, "ms_per_step": ms,
                         "us_per_sample": ms / b * 1e3, "L": L,
                         "ms_per_env_step": ms * L / T})
    return rows


# --------------------------------------------------------------------------- HER sampling
def her_times(fills, repeats: int) -> list[dict]:
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.data.replay_buffers import RandomSampler

    from bench_her import random_episodes
    from rgcrl_trl.envs import GoalReward
    from rgcrl_trl.her import HERTransform, make_her_replay_buffer

    reward = GoalReward(0.05)
    variants = {"Transform on whole episodes": lambda: TensorDictReplayBuffer(
        storage=LazyTensorStorage(10**6 // T), sampler=RandomSampler(), batch_size=BATCH,
        transform=HERTransform(reward, T))}
    buffer_type = type(make_her_replay_buffer(reward, episode_length=T,
                                              buffer_transitions=10 * T, batch_size=BATCH))
    if buffer_type is not TensorDictReplayBuffer:
        try:   # the two-step gather on TorchRL's one-tensor-per-key storage (before packing)
            from rgcrl_trl.her import HindsightReplayBuffer
            from rgcrl_trl.packed_storage import RowPackedTensorStorage  # noqa: F401
            variants["two-step gather, one tensor per key"] = lambda: HindsightReplayBuffer(
                storage=LazyTensorStorage(10**6 // T), sampler=RandomSampler(),
                batch_size=BATCH, transform=HERTransform(reward, T))
            name = "make_her_replay_buffer (two-step gather, row-packed storage)"
        except ImportError:
            name = "make_her_replay_buffer (two-step gather)"
        variants[name] = lambda: make_her_replay_buffer(
            reward, episode_length=T, buffer_transitions=10**6, batch_size=BATCH)
    rows = []
    for fill in fills:
        bufs = {name: make() for name, make in variants.items()}
        n_ep = fill // T
        for start in range(0, n_ep, 1000):
            chunk = random_episodes(min(1000, n_ep - start))
            for rb in bufs.values():
                rb.extend(chunk)
        wall, cpu = {name: [] for name in bufs}, {name: [] for name in bufs}
        for rb in bufs.values():
            for _ in range(10):
                rb.sample()
        for _ in range(repeats):          # interleaved: both samplers see the same load
            for name, rb in bufs.items():
                c0, t0 = time.thread_time(), time.perf_counter()
                rb.sample()
                wall[name].append(time.perf_counter() - t0)
                cpu[name].append(time.thread_time() - c0)
        for name in bufs:
            rows.append({"variant": name, "fill": fill,
                         "ms": statistics.median(cpu[name]) * 1e3,
                         "mean_ms": statistics.fmean(cpu[name]) * 1e3,
                         "wall_ms": statistics.median(wall[name]) * 1e3})
        del bufs
    for r in rows:
        first = next(x for x in rows if x["variant"] == r["variant"])
        r["x_first_fill"] = r["ms"] / first["ms"]
    return rows


# --------------------------------------------------------------------------- attacks
def attack_times(task: str, repeats: int, update_ms: float | None) -> list[dict]:
    from rgcrl_trl.attacks.measure import collect_states
    from rgcrl_trl.config import load_config
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic
    from rgcrl_trl.attacks.config import make_mixed_attack

    torch.manual_seed(0)
    env = make_env(task, seed=0)
    actor, _, normalizer = make_actor_critic(env)
    states = collect_states(env, actor, BATCH)
    normalizer.update(states)
    cfg = load_config(ROOT / "recipes" / "config_rgcrl.yaml", []).attack   # the defaults
    mixed = make_mixed_attack(cfg, actor, seed=0)
    wb, bb = mixed.whitebox, mixed.blackbox
    wb_name = f"white-box ({wb.step_rule}, J={wb.steps})"
    bb_name = f"black-box (I={bb.iterations}, C={bb.n_candidates})"
    rows = []
    with torch.no_grad():
        fwd = statistics.median(timed(lambda: actor(states.copy()), 50)[1]) * 1e3
        t_wb = statistics.median(timed(lambda: wb.perturb(states), repeats)[1]) * 1e3
        t_bb = statistics.median(timed(lambda: bb.perturb(states), max(2, repeats // 2))[1]) * 1e3
        f_wb = float(wb.divergence(states).mean())
        f_bb = float(bb.divergence(states).mean())
    t_mix = (1 - mixed.omega) * t_wb + mixed.omega * t_bb
    for name, ms, f in ((wb_name, t_wb, f_wb), (bb_name, t_bb, f_bb),
                        (f"mixed, expected ({1 - mixed.omega:g} wb + {mixed.omega:g} bb)", t_mix,
                         (1 - mixed.omega) * f_wb + mixed.omega * f_bb)):
        rows.append({"task": task, "attack": name, "ms": ms, "x_policy_fwd": ms / fwd,
                     "x_td3_update": (ms / update_ms) if update_ms else float("nan"),
                     "mean_f": f})
    return rows


# --------------------------------------------------------------------------- loops
#: settings of the loops: the paper's (Table I, L = 50) and candidates of the tuned protocol
LOOP_SETTINGS = {
    "paper": [],
    "tuned": ["replay.batch_size=2048", "collector.learning_steps=6"],
    "tuned L3": ["replay.batch_size=2048", "collector.learning_steps=3"],
    "tuned L2": ["replay.batch_size=2048", "collector.learning_steps=2"],   # --loop only
    "tuned protocol": ["protocol=tuned"],        # recipes/protocols/tuned.yaml as it stands (--loop only)
    "push hint": ["replay.batch_size=1024", "collector.learning_steps=12", "optim.gamma=0.95",
                  "optim.tau=0.05", "optim.action_l2=1.0"],
}
#: (method, settings, collection) of each loop; the SB3 row runs first
LOOPS = [("TD3-HER", "paper", "synchronous"), ("TD3-HER", "paper", "overlapped"),
         ("TD3-HER", "tuned", "overlapped"),
         ("RGCRL", "paper", "synchronous"), ("RGCRL", "paper", "overlapped"),
         ("RGCRL", "tuned", "synchronous"), ("RGCRL", "tuned", "overlapped"),
         ("RGCRL", "tuned L3", "overlapped"),
         ("RGCRL", "push hint", "synchronous"), ("RGCRL", "push hint", "overlapped")]
RECIPES = {"TD3-HER": "td3_her", "RGCRL": "rgcrl"}


def children_cpu_s() -> float:
    """CPU seconds (user + system) of this process's live child processes (the overlapped
    collector's worker), from ``/proc`` (0 where there is none)."""
    tick, me, total = os.sysconf("SC_CLK_TCK"), os.getpid(), 0.0
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == me:
            total += (int(fields[11]) + int(fields[12])) / tick
    return total


def recipe_loop(name: str, task: str, episodes: int, tmp: str, extra=()) -> dict:
    """Steady-state rate of a recipe: wall and CPU time from the end of its first episode to
    the end of its last one (setup, first episode and evaluation excluded), read at
    ``EpochEvaluation``'s per-episode call. ``cpu_s_per_step`` counts this process and its
    children (an overlapped collector's worker); ``learner_cpu_s_per_step`` this process."""
    from rgcrl_trl.training import EpochEvaluation

    module = load_recipe(name)
    args = [f"env.task={task}", "collector.epochs=1", f"collector.episodes_per_epoch={episodes}",
            "eval.episodes=1", "eval.final_episodes=1", "eval.attacked=false",
            "logger.backend=none", "logger.progress_bar=false", f"logger.out_dir={tmp}",
            f"logger.exp_name={name}_{task}", f"threads={torch.get_num_threads()}", *extra]
    marks, call = [], EpochEvaluation.__call__

    def marked(self, batch):
        marks.append((time.perf_counter(), time.process_time(), children_cpu_s()))
        return call(self, batch)
    EpochEvaluation.__call__ = marked
    try:
        module.main(args)
    finally:
        EpochEvaluation.__call__ = call
    steps = (len(marks) - 1) * T
    wall, cpu = marks[-1][0] - marks[0][0], marks[-1][1] - marks[0][1]
    worker = marks[-1][2] - marks[0][2]
    return {"wall_env_steps_per_s": steps / wall, "cpu_s_per_step": (cpu + worker) / steps,
            "learner_cpu_s_per_step": cpu / steps, "wall_s": wall}


def sb3_loop(task: str, episodes: int, warmup_episodes: int = 2) -> dict:
    """SB3 TD3 + HerReplayBuffer at the recipes' settings, timed after a warm-up."""
    from stable_baselines3 import TD3, HerReplayBuffer
    from stable_baselines3.common.noise import NormalActionNoise
    import numpy as np

    from rgcrl_trl.envs import make_env

    tenv = make_env(task, seed=0)   # kept alive: closing the wrapper disconnects pybullet
    genv = tenv._env                # same gym env: 50 fixed steps, success not terminal
    act_dim = genv.action_space.shape[0]
    model = TD3(
        "MultiInputPolicy", genv, learning_rate=1e-3, buffer_size=10**6, batch_size=BATCH,
        gamma=0.98, tau=0.005, policy_delay=2, target_policy_noise=0.2, target_noise_clip=0.5,
        train_freq=(1, "episode"), gradient_steps=-1,       # L = T learning steps per episode
        learning_starts=T, action_noise=NormalActionNoise(np.zeros(act_dim), 0.2 * np.ones(act_dim)),
        replay_buffer_class=HerReplayBuffer,
        replay_buffer_kwargs=dict(n_sampled_goal=4, goal_selection_strategy="future"),
        policy_kwargs=dict(net_arch=[256, 256]), seed=0, device="cpu", verbose=0)
    model.learn(warmup_episodes * T)
    c0, t0 = time.process_time(), time.perf_counter()
    model.learn(episodes * T, reset_num_timesteps=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    steps = episodes * T
    del model, tenv
    return {"wall_env_steps_per_s": steps / wall, "cpu_s_per_step": cpu / steps,
            "learner_cpu_s_per_step": cpu / steps, "wall_s": wall}


def loop_name(method: str, settings: str, collection: str) -> str:
    return f"{method} {settings} {collection}"


def loops(task: str, episodes: int, rgcrl_variants=(), selected=None) -> list[dict]:
    """SB3, then the recipes' loops of :data:`LOOPS` (or those whose names are in
    ``selected``), plus one synchronous RGCRL loop per entry of ``rgcrl_variants`` (a string
    of space-separated config overrides, e.g. ``"rgcac.robust_goals=desired"``)."""
    runs = []
    chosen = LOOPS
    if selected:   # any "<method> <settings> <collection>" of RECIPES x LOOP_SETTINGS
        chosen = []
        for name in selected:
            method, _, rest = name.partition(" ")
            settings, _, collection = rest.rpartition(" ")
            if (method not in RECIPES or settings not in LOOP_SETTINGS
                    or collection not in ("synchronous", "overlapped")):
                raise SystemExit(f"--loop {name!r}: must be '<method> <settings> <collection>' "
                                 f"with a method of {list(RECIPES)}, settings of "
                                 f"{list(LOOP_SETTINGS)}, collection synchronous|overlapped")
            chosen.append((method, settings, collection))
    for method, settings, collection in chosen:
        name = loop_name(method, settings, collection)
        extra = [*LOOP_SETTINGS[settings], f"collector.overlap={collection == 'overlapped'}".lower()]
        runs.append((name, lambda tmp, m=method, e=extra: recipe_loop(RECIPES[m], task, episodes,
                                                                      tmp, e)))
    for v in rgcrl_variants:
        runs.append((f"RGCRL, {v}", lambda tmp, v=v: recipe_loop("rgcrl", task, episodes, tmp,
                                                                  v.split())))
    try:
        import stable_baselines3  # noqa: F401
        runs.insert(0, ("SB3 TD3 + HerReplayBuffer", lambda tmp: sb3_loop(task, episodes)))
    except ImportError:
        print("stable-baselines3 not installed (pip install -e .[bench]); SB3 row skipped")
    rows = []
    for name, run in runs:
        with tempfile.TemporaryDirectory() as tmp:   # one run dir per loop: variants share a name
            load = os.getloadavg()[0]
            r = run(tmp)
            r["loop"], r["loadavg_before"] = name, load
            rows.append(r)
            print(f"  {name}: {r['wall_env_steps_per_s']:.1f} env steps/s (wall), "
                  f"{r['cpu_s_per_step'] * 1e3:.2f} CPU ms / env step, load {load:.2f}", flush=True)
    sb3 = next((r for r in rows if r["loop"].startswith("SB3")), None)
    for r in rows:
        r["x_sb3_speed"] = (r["wall_env_steps_per_s"] / sb3["wall_env_steps_per_s"]
                            if sb3 else float("nan"))
        r["x_sb3_speed_cpu"] = (sb3["cpu_s_per_step"] / r["cpu_s_per_step"]) if sb3 else float("nan")
        r["one_m_steps_h_wall"] = 1e6 / r["wall_env_steps_per_s"] / 3600
        r["full_run_min_wall"] = FULL_RUN_STEPS / r["wall_env_steps_per_s"] / 60
        r["full_run_min_cpu"] = FULL_RUN_STEPS * r["cpu_s_per_step"] / 60
    return rows


# --------------------------------------------------------------------------- memory
MEMORY_CHILD = r"""
import re, sys, torch
def hwm():  # peak RSS in KiB; VmHWM starts afresh at exec (ru_maxrss is inherited from the parent)
    return int(re.search(r"VmHWM:\s+(\d+)", open("/proc/self/status").read()).group(1))
torch.set_num_threads(1)
from rgcrl_trl.envs import goal_reward_fn, make_env
from rgcrl_trl.her import make_her_replay_buffer
task, n = sys.argv[1], int(sys.argv[2])
env = make_env(task, seed=0)
ep = env.rollout(50, break_when_any_done=False).exclude("collector")
base = hwm()
rb = make_her_replay_buffer(goal_reward_fn(env), episode_length=50, buffer_transitions=n)
chunk = ep.unsqueeze(0).expand(500, 50).clone()
for _ in range(n // 50 // 500):
    rb.extend(chunk)
for _ in range(20):
    rb.sample()
peak = hwm()
nbytes = sum(v.numel() * v.element_size() for v in rb.storage._storage.values(True, True))
print(len(rb) * 50, base, peak, nbytes)
"""


def memory(task: str = "PickAndPlace", transitions: int = 10**6) -> dict:
    out = subprocess.run([sys.executable, "-c", MEMORY_CHILD, task, str(transitions)],
                         capture_output=True, text=True, check=True, cwd=ROOT)
    stored, base, peak, nbytes = map(int, out.stdout.split()[-4:])
    return {"task": task, "transitions": stored, "rss_before_buffer_mib": base / 1024,
            "peak_rss_mib": peak / 1024, "storage_mib": nbytes / 2**20}


# --------------------------------------------------------------------------- main
SECTIONS = ("sim", "matmul", "update", "her", "attacks", "loops", "memory", "learner", "compile")
DEFAULT_SECTIONS = SECTIONS[:-2]   # learner and compile: opt-in (minutes)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--short", action="store_true", help="quick check: fewer steps and repeats")
    p.add_argument("--only", nargs="+", choices=SECTIONS, default=list(DEFAULT_SECTIONS),
                   help="sections to run (default: all but compile)")
    p.add_argument("--task", default="PickAndPlace", help="task of the loops and attacks")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--json", help="also write every row to this file")
    p.add_argument("--rgcrl-variant", action="append", default=[],
                   help="loops: one more RGCRL loop with these space-separated overrides "
                        "(repeatable), e.g. 'rgcac.robust_goals=desired'")
    p.add_argument("--loop", action="append", default=[],
                   help="loops: run only this loop (repeatable), '<method> <settings> "
                        "<collection>', e.g. 'RGCRL tuned overlapped'; default: all of LOOPS")
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    short = args.short
    res: dict = {"argv": sys.argv[1:], "threads": args.threads, "date": time.strftime("%Y-%m-%d %H:%M"),
                 "torch": torch.__version__}
    tables = []
    print(f"bench_training: {res['date']}, torch {torch.__version__}, threads {args.threads}, "
          f"{'short' if short else 'full'} mode, loadavg {open('/proc/loadavg').read().split()[:3]}",
          flush=True)

    from rgcrl_trl.envs import make_env
    env = make_env(args.task, seed=0)
    res["matmul"] = matmul_rate(repeats=5 if short else 20)
    rate = res["matmul"]["gflops_peak"]
    if "matmul" in args.only:
        m = res["matmul"]
        tables.append(md_table("sgemm rate (the floor's denominator)", ["shape", "GFLOP/s"],
                               [["1024 x 1024 x 1024", m["gflops_1024"]],
                                ["256 x 256 x 256", m["gflops_256"]]]))
    if "sim" in args.only:
        rows = res["sim"] = sim_rates(300 if short else 2000)
        tables.append(md_table("Simulator, random actions",
                               ["task", "raw gym steps/s", "raw CPU ms / step",
                                "TorchRL GymWrapper steps/s", "its CPU ms / step"],
                               [[r["task"], r["raw_steps_per_s"], r["raw_cpu_ms"],
                                 r["torchrl_steps_per_s"], r["torchrl_cpu_ms"]] for r in rows]))
    update_ms = None
    if "update" in args.only:
        rows = res["update"] = update_times(env, 15 if short else 100, rate)
        update_ms = rows[0]["ms"]
        tables.append(md_table(
            f"One learning step, {args.task} batch {BATCH} (floor = matmul FLOPs / {rate:.0f} GFLOP/s)",
            ["loss", "stepper", "CPU ms", "wall ms", "GFLOP", "floor ms", "x floor",
             "x torchrl TD3"],
            [[r["method"], r["variant"], r["ms"], r["wall_ms"], r["gflop"], r["floor_ms"], r["x_floor"],
              r["x_td3_torchrl"]] for r in rows]))
    if "compile" in args.only:
        r = res["compile"] = compile_lever(env, 20 if short else 100)
        tables.append(md_table("torch.compile of the critic loss + backward (CPU ms)",
                               ["compile s (wall)", "eager ms", "compiled ms", "compiled / eager"],
                               [[r["compile_s"], r["eager_ms"], r["compiled_ms"],
                                 r["compiled_ms"] / r["eager_ms"]]]))
    if "learner" in args.only:
        rows = res["learner"] = learner_costs(args.task, 5 if short else 20)
        tables.append(md_table(
            f"Learning step by batch size, {args.task} (HER sample + attack + update + target; "
            f"L scaled to {SAMPLES_PER_ENV_STEP:g} gradient samples per env step)",
            ["method", "batch", "CPU ms / step", "us / sample", "L", "learner ms / env step"],
            [[r["method"], r["batch"], r["ms_per_step"], r["us_per_sample"], r["L"],
              r["ms_per_env_step"]] for r in rows]))
    if "her" in args.only:
        rows = res["her"] = her_times((10**4, 10**5, 10**6), 50 if short else 300)
        tables.append(md_table("HER sample, batch 256, PickAndPlace dimensions",
                               ["sampler", "fill", "median CPU ms", "mean CPU ms",
                                "median wall ms", "x at 1e4 (CPU)"],
                               [[r["variant"], f"{r['fill']:.0e}", r["ms"], r["mean_ms"],
                                 r["wall_ms"], r["x_first_fill"]] for r in rows]))
    if "attacks" in args.only:
        rows = res["attacks"] = attack_times(args.task, 3 if short else 10, update_ms)
        if not short and args.task != "Reach":
            rows += attack_times("Reach", 10, update_ms)
        tables.append(md_table(
            "Attacks, batch 256, random actor with fitted normaliser, the recipes' attack and budget",
            ["task", "attack", "CPU ms", "x policy forward", "x TD3 update (torchrl)", "mean f"],
            [[r["task"], r["attack"], r["ms"], r["x_policy_fwd"], r["x_td3_update"], r["mean_f"]]
             for r in rows]))
    if "loops" in args.only:
        rows = res["loops"] = loops(args.task, 10 if short else 24,   # 50-step episodes per loop
                                    args.rgcrl_variant, args.loop)
        tables.append(md_table(
            f"Training loops, {args.task}, the whole machine ({os.cpu_count()} cores); "
            f"settings: " + "; ".join(f"{k}: {' '.join(v) or 'batch 256, L 50 (Table I)'}"
                                      for k, v in LOOP_SETTINGS.items()),
            ["loop", "env steps/s (wall)", "x SB3 (wall)", "CPU ms / env step (all processes)",
             "learner CPU ms / env step", "1 M steps, h (wall)", "load before"],
            [[r["loop"], r["wall_env_steps_per_s"], r["x_sb3_speed"], r["cpu_s_per_step"] * 1e3,
              r["learner_cpu_s_per_step"] * 1e3, r["one_m_steps_h_wall"], r["loadavg_before"]]
             for r in rows]))
    if "memory" in args.only:
        r = res["memory"] = memory(args.task, 10**6)
        tables.append(md_table("Peak memory, full HER buffer (subprocess)",
                               ["task", "transitions", "RSS before buffer MiB", "peak RSS MiB",
                                "storage MiB"],
                               [[r["task"], r["transitions"], r["rss_before_buffer_mib"],
                                 r["peak_rss_mib"], r["storage_mib"]]]))
    print("\n\n".join(tables))
    print(f"\nloadavg at the end: {open('/proc/loadavg').read().split()[:3]}")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=1, default=float))
    return res


if __name__ == "__main__":
    main()
