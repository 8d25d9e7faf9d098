"""Trainer hooks shared by every recipe (paper, Algorithm 2's outer loops).

A recipe builds a :class:`torchrl.trainers.Trainer` whose collector yields one whole episode
per batch (``frames_per_batch = T``) and whose ``optim_steps_per_batch`` is ``L``, the
learning steps after each episode; the project's own steps are hooks that a user can
register in a Trainer of their own:

=========================  ======================  ==========================================
hook                       trainer stage           what it does
=========================  ======================  ==========================================
:class:`NormalizerHook`    ``batch_process``       folds the new episode into the input stats
:class:`EpisodeReplay`     ``batch_process`` /     stores the episode as one buffer element;
                           ``process_optim_batch`` samples a HER-relabelled batch per step
:class:`ReplayRefill`      ``batch_process``       after a replay drop: no learning steps until
                                                   the buffer is refilled
:class:`TrainLog`          ``post_optim_complete`` logs the mean losses under ``train/``
:class:`EpochEvaluation`   ``post_steps_log``      every epoch: clean success rate (``eval/``)
:class:`FinalArtifacts`    ``shutdown``            checkpoint (state dicts) + JSON summary
=========================  ======================  ==========================================

Target networks are updated after every learning step (Algorithm 2, line 18):
``TargetNetUpdaterHook`` registered on ``post_optim``.
"""
from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Callable

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.trainers import ReplayBufferTrainer, Trainer, TrainerHookBase

from rgcrl_trl.run_files import (CHECKPOINT_FORMAT, REPLAY_DROPPED, STATE_FILE, atomic_torch_save,
                                 atomic_write_json)
from rgcrl_trl.logger import cfg_to_dict  # noqa: F401 (a public name here before)
from rgcrl_trl.rollouts import evaluate_policy
from rgcrl_trl.steppers import SummedLossStepper  # noqa: F401 (a public name here before)


class NormalizerHook(TrainerHookBase):
    """Updates an :class:`~rgcrl_trl.models.InputNormalizer` with each collected episode.

    The goal statistics see both the desired goals and the achieved goals of the episode,
    because HER feeds achieved goals to the networks as goals.
    """

    def __init__(self, normalizer, achieved_goal_key=("next", "achieved_goal")):
        self.normalizer = normalizer
        self.achieved_goal_key = achieved_goal_key

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if self.normalizer is not None:
            device = self.normalizer.obs.mean.device   # the learner's (the episode's: the CPU)
            self.normalizer.obs.update(batch.get(self.normalizer.obs_key).to(device))
            dim = self.normalizer.goal.mean.numel()
            goals = torch.cat([batch.get(self.normalizer.goal_key).reshape(-1, dim),
                               batch.get(self.achieved_goal_key).reshape(-1, dim)])
            self.normalizer.goal.update(goals.to(device))
        return batch

    def state_dict(self) -> dict[str, Any]:
        return {} if self.normalizer is None else self.normalizer.state_dict()

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        if self.normalizer is not None and state_dict:
            self.normalizer.load_state_dict(state_dict)

    def register(self, trainer: Trainer, name: str = "normalizer"):
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)


class EpisodeReplay(ReplayBufferTrainer):
    """``ReplayBufferTrainer`` that stores each collector batch as *one* episode element.

    The collector yields ``[T]`` (one episode); it is written as ``[1, T]`` so the buffer's
    :class:`~rgcrl_trl.her.HERTransform` can relabel within episodes. Sampling returns the
    relabelled ``[batch_size]`` transitions.
    """

    def extend(self, batch: TensorDictBase) -> TensorDictBase:
        episodes = batch.unsqueeze(0) if batch.ndim == 1 else batch
        self.replay_buffer.extend(episodes.exclude("collector").cpu())
        return batch

    # torchrl's storage state_dict holds the whole preallocated storage (20000 episodes for
    # 1e6 transitions: 130 MB for 6 Reach episodes), and its load_state_dict into a lazy
    # storage loses the batch size and dim names: a checkpoint keeps the filled episodes as a
    # nested dict of tensors, and loading writes them back through the storage.
    def state_dict(self) -> dict[str, Any]:
        rb = self.replay_buffer
        n = len(rb.storage)
        episodes = rb.storage[:n].clone() if n else None  # a view would save it all
        return {"len": n, "episodes": episodes.to_dict() if n else {},
                "batch_size": list(episodes.batch_size) if n else [],
                "names": list(episodes.names) if n else [],
                "writer": rb.writer.state_dict(), "sampler": rb.sampler.state_dict()}

    def load_state_dict(self, state_dict) -> None:
        rb = self.replay_buffer
        rb.empty()
        n = int(state_dict["len"])
        if n:
            episodes = TensorDict(state_dict["episodes"], batch_size=state_dict["batch_size"])
            episodes.names = state_dict["names"]
            rb.storage.set(torch.arange(n), episodes)
        rb.writer.load_state_dict(state_dict["writer"])
        rb.sampler.load_state_dict(state_dict["sampler"])

    def register(self, trainer: Trainer, name: str = "replay_buffer"):
        trainer.register_op("batch_process", self.extend)
        trainer.register_op("process_optim_batch", self.sample)
        trainer.register_module(name, self)


class ReplayRefill(TrainerHookBase):
    """After a resume from a portable state (:mod:`rgcrl_trl.resume`: the replay
    buffer was dropped), collect ``transitions`` env steps with the restored policy, its
    exploration included, before the learning steps go on (``replay.refill_transitions``).

    Without it the restored networks take their ``L`` learning steps per episode from the
    first episode on, on a buffer of a few episodes: a late run overfits them and forgets
    what it knew (docs/results.md, "Resuming without the replay buffer"). A run
    that never lost its buffer is not touched. The refill's env steps count towards the run's
    total, so the run ends at the same env step with that many fewer learning steps; where the
    refill ended is added to the drop's record (``learning_resumed_at``).

    A ``batch_process`` hook after :class:`EpisodeReplay` (it sees the new episode stored): it
    sets the Trainer's ``optim_steps_per_batch`` to 0 while the buffer holds fewer than
    ``transitions`` transitions since the last drop, and back to its own value after.
    """

    def __init__(self, buffer, transitions: int, *, episode_steps: int, drops: Callable[[], list]):
        self.buffer, self.drops, self.episode_steps = buffer, drops, episode_steps
        # a buffer smaller than the refill is refilled when full
        self.transitions = min(int(transitions), buffer.storage.max_size * episode_steps)
        self.trainer: Trainer | None = None
        self.learning_steps: int | None = None   # the Trainer's own L, read at register
        self.was_refilling = False

    def stored(self) -> int:
        return len(self.buffer) * self.episode_steps

    def refilling(self) -> bool:
        """A drop is on record and the buffer holds fewer transitions than the refill (a run
        that refilled and then trained on never has so few again, unless dropped again)."""
        return bool(self.drops()) and self.stored() < self.transitions

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        if self.refilling():
            if not self.was_refilling:
                print(f"[refill] the replay buffer was dropped at env step "
                      f"{self.drops()[-1]['env_steps']}: {self.stored()} transitions stored, "
                      f"collecting up to {self.transitions} with the restored policy before "
                      f"learning goes on", flush=True)
            self.was_refilling = True
            self.trainer.optim_steps_per_batch = 0
            return batch
        if self.was_refilling:
            at = int(self.trainer.collected_frames) + batch.numel()   # after this episode
            self.drops()[-1].update(refill_transitions=self.transitions, learning_resumed_at=at)
            print(f"[refill] {self.stored()} transitions stored: learning resumes at env step "
                  f"{at}", flush=True)
            self.was_refilling = False
        self.trainer.optim_steps_per_batch = self.learning_steps
        return batch

    def register(self, trainer: Trainer, name: str = "replay_refill"):
        self.trainer, self.learning_steps = trainer, trainer.optim_steps_per_batch
        trainer.register_op("batch_process", self)


class TrainLog(TrainerHookBase):
    """Logs the learning steps' mean losses under ``train/`` (stable, prefixed names).

    ``last`` keeps the latest values (the evaluation rows of the curve include them).
    """

    def __init__(self):
        self.last: dict = {}

    def __call__(self, optim_steps: int, average_losses: TensorDictBase | None) -> dict:
        out = {"train/optim_steps": optim_steps}
        if average_losses is not None:
            for key, value in average_losses.items():
                if isinstance(value, torch.Tensor) and value.numel() == 1:
                    out[f"train/{key}"] = float(value)
        self.last = out
        return out

    def register(self, trainer: Trainer, name: str = "train_log"):
        trainer.register_op("post_optim_complete_log", self)


class EpochEvaluation(TrainerHookBase):
    """Every ``every_epochs`` epochs: success rate of the deterministic policy on ``env``.

    Logs ``eval/success_rate``, ``eval/return``, ``epoch``, ``time/env_steps_per_s`` and
    ``time/elapsed_s``, prints one line per evaluation, and keeps the curve in ``history``.
    Extra evaluations (e.g. under attack) are added with ``extra={"eval_attacked": fn}``,
    where ``fn(policy, episodes) -> dict`` of metrics. With ``seed``, the env is re-seeded
    before every evaluation, so every epoch is tested on the same episodes and a figure
    depends on the weights and the seed only (not on earlier evaluations or a resume).
    """

    def __init__(self, env, policy, *, episodes: int, episode_steps: int,
                 episodes_per_epoch: int, every_epochs: int = 1,
                 extra: dict[str, Callable[[Any, int], dict]] | None = None, verbose: bool = True,
                 progress_path: str | Path | None = None,
                 train_metrics: Callable[[], dict] | None = None, seed: int | None = None):
        self.env, self.policy = env, policy
        self.episodes, self.episode_steps = episodes, episode_steps
        self.episodes_per_epoch, self.every_epochs = episodes_per_epoch, every_epochs
        self.extra = extra or {}
        self.verbose = verbose
        self.progress_path = progress_path  # curve rewritten (atomically) after each evaluation
        self.train_metrics = train_metrics  # e.g. TrainLog's latest train/ values, for the curve
        self.seed = seed  # if set, env.set_seed(seed) before every evaluation (same test episodes)
        self.episodes_seen = 0
        self.history: list[dict] = []
        self._t0 = time.perf_counter()
        self._elapsed_before = 0.0  # wall time of earlier (resumed) segments
        self.eval_time = 0.0  # wall time spent in evaluations (excluded from train rates)

    def elapsed(self) -> float:
        return self._elapsed_before + time.perf_counter() - self._t0

    def train_steps_per_s(self) -> float:
        """Environment steps per second of the training loop (collection + learning)."""
        train_time = self.elapsed() - self.eval_time
        return self.episodes_seen * self.episode_steps / max(train_time, 1e-9)

    def __call__(self, batch: TensorDictBase | None) -> dict | None:
        self.episodes_seen += 1
        if self.episodes_seen % (self.episodes_per_epoch * self.every_epochs):
            return None
        epoch = self.episodes_seen // self.episodes_per_epoch
        env_steps = self.episodes_seen * self.episode_steps
        t_eval = time.perf_counter()
        row = {"epoch": epoch, "env_steps": env_steps}
        if self.seed is not None:
            self.env.set_seed(self.seed)
        row.update({f"eval/{k}": v for k, v in evaluate_policy(
            self.env, self.policy, self.episodes, self.episode_steps).items() if k != "episodes"})
        for prefix, fn in self.extra.items():
            row.update({f"{prefix}/{k}": v for k, v in fn(self.policy, self.episodes).items()})
        if self.train_metrics is not None:
            row.update(self.train_metrics())
        self.eval_time += time.perf_counter() - t_eval
        row["time/elapsed_s"] = self.elapsed()
        row["time/train_env_steps_per_s"] = self.train_steps_per_s()
        self.history.append(row)
        if self.progress_path is not None:
            atomic_write_json({"curve": self.history}, self.progress_path)
        if self.verbose:
            shown = ", ".join(f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
                              for k, v in row.items())
            print(f"[eval] {shown}", flush=True)
        return row

    def state_dict(self) -> dict[str, Any]:
        return {"episodes_seen": self.episodes_seen, "history": self.history,
                "elapsed": self.elapsed(), "eval_time": self.eval_time}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.episodes_seen = int(state_dict["episodes_seen"])
        self.history = list(state_dict["history"])
        self._elapsed_before = float(state_dict.get("elapsed", 0.0))
        self.eval_time = float(state_dict.get("eval_time", 0.0))
        self._t0 = time.perf_counter()

    def register(self, trainer: Trainer, name: str = "evaluation"):
        trainer.register_op("post_steps_log", self)
        trainer.register_module(name, self)


class FinalArtifacts(TrainerHookBase):
    """At shutdown: ``checkpoint.pt`` (state dicts, loadable with ``weights_only=True``) and
    ``summary.json`` (config, final and per-epoch metrics, timings) in ``run_dir``.

    ``modules`` maps names to objects with ``state_dict()`` (networks, loss, optimisers).
    ``final_eval`` is called once after training for the final metrics. ``drops`` returns
    where the run's replay buffer was dropped (:attr:`rgcrl_trl.resume.RunState.replay_dropped`),
    recorded in both files when there is any.

    Only a run that completed its ``total_frames`` (every collected episode went through its
    learning steps) writes them; a run stopped by a signal or an error writes nothing here
    (its ``state.pt``, if any, is the resume point) and ``completed`` stays ``False``. Once
    the artifacts are written, ``state.pt`` is deleted unless ``keep_state``.
    """

    def __init__(self, run_dir: str | Path, config: dict, modules: dict[str, Any],
                 evaluation: EpochEvaluation, final_eval: Callable[[], dict] | None = None,
                 counters: Callable[[], dict] | None = None, logger=None,
                 total_frames: int | None = None, keep_state: bool = True,
                 drops: Callable[[], list] | None = None):
        self.run_dir = Path(run_dir)
        self.logger = logger
        self.config, self.modules, self.evaluation = config, modules, evaluation
        self.final_eval, self.counters = final_eval, counters
        self.total_frames, self.keep_state = total_frames, keep_state
        self.drops = drops
        from rgcrl_trl.export import code_commit
        self.commit = code_commit()
        self.summary: dict | None = None
        self.completed = False

    def __call__(self) -> None:
        steps = self.evaluation.episodes_seen * self.evaluation.episode_steps
        if self.total_frames is not None and steps < self.total_frames:
            state = self.run_dir / STATE_FILE
            print(f"[stopped] after {steps} of {self.total_frames} env steps; "
                  + (f"resume with resume=true from {state}" if state.is_file() else
                     "no state.pt to resume from"), flush=True)
            return
        elapsed = self.evaluation.elapsed()  # training time: taken before the final evaluation
        train_rate = self.evaluation.train_steps_per_s()
        t_final = time.perf_counter()
        final = self.final_eval() if self.final_eval is not None else {}
        final_eval_s = time.perf_counter() - t_final
        counters = self.counters() if self.counters is not None else {}
        dropped = self.drops() if self.drops is not None else None
        ckpt = {"format": CHECKPOINT_FORMAT, "config": self.config, "counters": counters,
                "commit": self.commit,
                # resumed from a portable state (rgcrl_trl.resume): a release says so
                **({REPLAY_DROPPED: dropped} if dropped else {}),
                **{name: m.state_dict() for name, m in self.modules.items()}}
        atomic_torch_save(ckpt, self.run_dir / "checkpoint.pt")
        self.summary = {
            "config": self.config,
            "final": final,
            "counters": counters,
            "env_steps": steps,
            "wall_time_s": elapsed,
            "eval_time_s": self.evaluation.eval_time,
            "final_eval_s": final_eval_s,
            "train_env_steps_per_s": train_rate,
            "curve": self.evaluation.history,
            "checkpoint": str(self.run_dir / "checkpoint.pt"),
            "commit": self.commit,   # the code of the process that finished the run
        }
        if dropped:
            self.summary[REPLAY_DROPPED] = dropped
        atomic_write_json(self.summary, self.run_dir / "summary.json")
        self.completed = True
        if not self.keep_state:
            (self.run_dir / STATE_FILE).unlink(missing_ok=True)
        if self.logger is not None:
            for key, value in final.items():
                if isinstance(value, (int, float)):
                    self.logger.log_scalar(f"final/{key}", value, step=steps)
            experiment = getattr(self.logger, "experiment", None)
            if hasattr(experiment, "finish"):  # wandb: flush and close the (offline) run
                experiment.finish()
        print(f"[done] final={final} wall_time_s={elapsed:.1f} "
              f"train_env_steps_per_s={self.summary['train_env_steps_per_s']:.1f} -> {self.run_dir}",
              flush=True)

    def register(self, trainer: Trainer, name: str = "final_artifacts"):
        trainer.register_op("shutdown", self)
