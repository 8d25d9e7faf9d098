"""Resuming a run: its ``state.pt``, the configs it may resume under, and its portable copy.

* ``state.pt`` — everything a killed run needs to continue (:class:`RunState`): the trainer's
  state (networks, target networks, the loss's ``log_lambda``, the collector, the replay
  buffer's storage and cursor, the normaliser statistics, the evaluation curve, the counters
  of every registered hook, the optimisers through the stepper), torch's RNG, the attack
  generators, the envs' goal-sampler seed sequences and the wandb run id. Written every
  ``checkpoint.every_epochs`` epochs and when a run is stopped by SIGINT / SIGTERM; a run
  restarted with ``resume=true`` continues from it, and repeats the uninterrupted run exactly
  on CPU (tested).
* the config: a run resumes only under the config it was saved with, but for
  :data:`RESUMABLE_OVERRIDES` and the :data:`ADDED_FIELDS` at their old behaviour
  (:func:`config_differences`); a trainer section in an older layout is brought to the
  current one (:func:`migrate_trainer_state`).
* a *portable state* (:func:`without_replay`, :func:`save_portable_state`) — a ``state.pt``
  less its replay buffer, a few MB instead of ~230 bytes per stored env step, small enough to
  carry off a machine that may not come back (e.g. committed). A run resumed from it goes on
  with the same weights, optimisers, counters and RNGs, but refills its buffer from empty
  (``replay.refill_transitions`` env steps without learning first,
  :class:`rgcrl_trl.training.ReplayRefill`): it is not the uninterrupted run, so the drop is
  recorded (``"replay_dropped"``), announced on resume, carried into later ``state.pt`` s and
  written into ``summary.json``.

Files are written and read as :mod:`rgcrl_trl.run_files` says (atomically;
``torch.load(weights_only=True)``).
"""
from __future__ import annotations

import time
from pathlib import Path

import torch
from torchrl.trainers import Trainer, TrainerHookBase

from rgcrl_trl.run_files import (CHECKPOINT_FILE, CHECKPOINT_FORMAT, REPLAY_DROPPED, STATE_FILE,
                                 atomic_torch_save, load_checkpoint)
from rgcrl_trl.trainer_access import registered_modules, stop_requested

#: exit status of a recipe (and of the sweep) whose run a signal stopped, state.pt written
STOPPED = 3
#: fields a resumed run may change; any other difference from the saved config is refused
#: (``logger.out_dir``: the run is found by its directory, so a run directory moved, or
#: restored on another machine under another path, resumes from where it is now)
RESUMABLE_OVERRIDES = ("resume", "threads", "logger.progress_bar", "logger.out_dir",
                       "logger.video", "collector.epochs", "eval.final_episodes",
                       "checkpoint.every_epochs", "checkpoint.keep_state",
                       "replay.refill_transitions")


def _flatten(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


#: fields added to the configs after runs were saved, with the value that reproduces what
#: those runs did: a saved config without the field resumes when the current value is it
ADDED_FIELDS = {"rgcac.train_attack": "mixed", "optim.action_l2": 0.0, "env.grasp_start": 0.0,
                "protocol": "paper", "attack.blackbox_surrogate": "closed_form",
                "collector.overlap": False, "device": "cpu",
                "optim.clip_target": False, "model.hidden": [256, 256]}


def config_differences(saved: dict, current: dict) -> list[str]:
    """``key: saved -> current`` for every field that differs, except :data:`RESUMABLE_OVERRIDES`
    and the :data:`ADDED_FIELDS` that a saved config lacks and the current one has at their
    old behaviour."""
    a, b = _flatten(saved), _flatten(current)
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if k not in RESUMABLE_OVERRIDES and a.get(k) != b.get(k)
            and not (k not in a and k in ADDED_FIELDS and b.get(k) == ADDED_FIELDS[k])]


def migrate_trainer_state(saved: dict, trainer: Trainer) -> dict:
    """The ``state.pt`` trainer section ``saved`` in the layout ``trainer`` reads.

    Migrates one older layout of format 1, the *hook layout*: the dual step of Eq. 26 is a
    Trainer hook saved as ``dual_variable_step`` (``{"optimizer": <lambda Adam state>}``) and
    the loss-side attack a ``process_optim_batch`` hook saved as ``optim_batch_op0`` (a call
    counter). In the current layout both are parts of the RGCAC stepper: the Adam state moves
    to ``optimization_stepper["optimizer_lambda"]``, and the counter is dropped (the
    stepper's ``update_counter`` counts the same steps). ``saved`` itself is not changed.
    Any other section the trainer reads and ``saved`` lacks is reported by name rather than
    as a ``KeyError`` from inside torchrl.
    """
    saved = dict(saved)
    # the keys Trainer.load_state_dict will read (without building a whole state dict)
    current = {"collector", "loss_module", "state"} | set(registered_modules(trainer))
    stepper = saved.get("optimization_stepper")
    if ("dual_variable_step" not in current and "dual_variable_step" in saved
            and isinstance(stepper, dict) and "optimizer_lambda" not in stepper):
        stepper = dict(stepper)
        stepper["optimizer_lambda"] = saved.pop("dual_variable_step")["optimizer"]
        saved["optimization_stepper"] = stepper
        saved.pop("optim_batch_op0", None)   # the attack hook's counter: the stepper's own
    missing = sorted(set(current) - set(saved))
    if missing:
        raise ValueError(f"this state.pt has no saved state for {missing} (it was written by a "
                         f"different version of rgcrl-trl or a different recipe); it cannot be "
                         f"resumed with this code")
    return saved


#: generators of the hook layout (:func:`migrate_trainer_state`), saved under the hook's name:
#: current name -> name in that layout (read by RunState.restore)
GENERATOR_ALIASES = {"stepper.attack": "optim_batch_op0.1"}


def saved_wandb_id(run_dir: str | Path) -> str | None:
    """The wandb run id stored in ``run_dir/state.pt`` (``None`` if there is none)."""
    path = Path(run_dir) / STATE_FILE
    if not path.is_file():
        return None
    return load_checkpoint(path, kind="state").get("wandb_id")


class RunState(TrainerHookBase):
    """Periodic and on-stop ``state.pt`` of a run, and its restoration (see the module doc).

    Args:
        run_dir: the run directory.
        config: the run's config as a dict (stored, and compared on resume).
        every_episodes: save after every this many collected episodes (one epoch by default).
        envs: ``{name: env}`` built by :func:`rgcrl_trl.envs.make_env` whose goal-sampler
            state is saved (the training and the evaluation env).
        generators: ``{name: torch.Generator}`` saved too (e.g. the loss-side attack's).
        logger: its wandb run id is saved, so a resumed run logs to the same run.
    """

    def __init__(self, run_dir: str | Path, config: dict, *, every_episodes: int,
                 envs: dict | None = None, generators: dict | None = None, logger=None):
        if not (isinstance(every_episodes, int) and every_episodes >= 1):
            raise ValueError(f"every_episodes must be an int >= 1, got {every_episodes!r}")
        self.run_dir, self.config = Path(run_dir), config
        self.every_episodes = every_episodes
        self.envs, self.generators = envs or {}, generators or {}
        self.logger = logger
        self.trainer: Trainer | None = None
        self.episodes = 0
        self.saves: list[dict] = []  # {"env_steps", "seconds"} of each save (fault-injection figures)
        self.replay_dropped: list[dict] = []  # restored from a portable state (module doc)

    @property
    def path(self) -> Path:
        return self.run_dir / STATE_FILE

    def state(self) -> dict:
        from rgcrl_trl.envs import env_rng_state

        experiment = getattr(self.logger, "experiment", None)
        return {
            "format": CHECKPOINT_FORMAT, "kind": "state", "config": self.config,
            "episodes": self.episodes,
            "trainer": self.trainer.state_dict(),
            "torch_rng": torch.get_rng_state(),
            "generators": {k: g.get_state() for k, g in self.generators.items()},
            "envs": {k: env_rng_state(e) for k, e in self.envs.items()},
            "wandb_id": getattr(experiment, "id", None),
            **({REPLAY_DROPPED: self.replay_dropped} if self.replay_dropped else {}),
        }

    def save(self) -> None:
        t0 = time.perf_counter()
        atomic_torch_save(self.state(), self.path)
        self.saves.append({"env_steps": int(self.trainer.collected_frames),
                           "seconds": time.perf_counter() - t0})

    def __call__(self, batch=None) -> None:
        """``post_steps_log`` (after the epoch's evaluation): save every ``every_episodes``."""
        self.episodes += 1
        if self.episodes % self.every_episodes == 0:
            self.save()

    def restore(self, state: dict | None = None) -> dict:
        """Load ``state.pt`` (or ``state``) into the registered trainer, RNGs and envs."""
        from rgcrl_trl.envs import set_env_rng_state

        state = load_checkpoint(self.path, kind="state") if state is None else state
        diff = config_differences(state["config"], self.config)
        if diff:
            from rgcrl_trl.config import ConfigError
            raise ConfigError(f"cannot resume {str(self.path)!r} with a different config: "
                             f"{diff}; only {list(RESUMABLE_OVERRIDES)} may change")
        self.trainer.load_state_dict(migrate_trainer_state(state["trainer"], self.trainer))
        if self.trainer.collected_frames >= self.trainer.total_frames \
                and (self.run_dir / CHECKPOINT_FILE).is_file():
            raise ValueError(
                f"{str(self.path)!r} is a completed run ({self.trainer.collected_frames} of "
                f"{self.trainer.total_frames} env steps); raise collector.epochs to train on")
        # (all steps done but no checkpoint.pt: killed during the final evaluation;
        # rgcrl_trl.pipeline.train then only writes the final artifacts)
        self.episodes = int(state["episodes"])
        self.replay_dropped = list(state.get(REPLAY_DROPPED, []))
        if self.replay_dropped:
            drop, replay = self.replay_dropped[-1], state["trainer"].get("replay_buffer")
            if isinstance(replay, dict) and replay.get("len"):   # refilled since the drop
                print(f"[resume] {str(self.path)!r}: its replay buffer was dropped at env step "
                      f"{drop['env_steps']} (on record) and refilled since; it resumes with "
                      f"that buffer", flush=True)
            else:
                print(f"[resume] {str(self.path)!r} is a portable state: its replay buffer "
                      f"({drop['transitions']} transitions) was dropped at env step "
                      f"{drop['env_steps']}; training goes on from an empty buffer", flush=True)
        torch.set_rng_state(state["torch_rng"])
        for name, g in self.generators.items():
            saved = state["generators"]
            g.set_state(saved[name] if name in saved else saved[GENERATOR_ALIASES[name]])
        for name, env in self.envs.items():
            set_env_rng_state(env, state["envs"][name])
        # the collector's env was reset when the collector was built: reset it again, which
        # repeats the episode start that the saved run was at
        self.trainer.collector.reset()
        return state

    def on_stop(self) -> None:
        """``shutdown``: a run stopped early by a signal saves its state at that boundary."""
        if self.trainer is not None and stop_requested(self.trainer):
            self.save()

    def register(self, trainer: Trainer, name: str = "run_state"):
        self.trainer = trainer
        trainer.register_op("post_steps_log", self)
        trainer.register_op("shutdown", self.on_stop)


def without_replay(state: dict) -> dict:
    """A portable copy of a ``state.pt`` dict: the same, with an empty replay buffer and the
    drop appended to ``state["replay_dropped"]`` (``env_steps``, ``transitions``).

    The buffer is the ``trainer["replay_buffer"]`` section of
    :class:`rgcrl_trl.training.EpisodeReplay` (``len`` episodes); its writer restarts at 0,
    as a fresh buffer's. Loads with any rgcrl-trl that reads ``state.pt``: that code reads
    an empty buffer as it reads a fresh run's."""
    if not isinstance(state, dict) or state.get("kind") != "state":
        what = state.get("kind", "checkpoint") if isinstance(state, dict) else type(state)
        raise ValueError(f"without_replay needs a state.pt dict (kind 'state'), got {what!r}")
    replay = state["trainer"].get("replay_buffer")
    if not isinstance(replay, dict) or "len" not in replay or "episodes" not in replay:
        raise ValueError("this state.pt has no replay_buffer section of EpisodeReplay's layout "
                         f"(trainer sections: {sorted(state['trainer'])})")
    episodes = replay["episodes"]
    steps = replay["batch_size"][1] if len(replay["batch_size"]) > 1 else 1
    transitions = int(replay["len"]) * int(steps) if episodes else 0
    empty = {**replay, "len": 0, "episodes": {}, "batch_size": [], "names": [],
             "writer": {**replay["writer"], "_cursor": 0, "_write_count": 0}}
    drop = {"env_steps": int(state["trainer"]["state"]["collected_frames"]),
            "transitions": transitions}
    drops = list(state.get(REPLAY_DROPPED, []))
    if not (transitions == 0 and drops and drops[-1]["env_steps"] == drop["env_steps"]):
        drops.append(drop)   # (a portable state not resumed since is portable already)
    return {**state, "trainer": {**state["trainer"], "replay_buffer": empty},
            REPLAY_DROPPED: drops}


def save_portable_state(src: str | Path, dst: str | Path) -> dict:
    """Write :func:`without_replay` of the ``state.pt`` at ``src`` to ``dst`` (atomically);
    returns the drop it recorded."""
    portable = without_replay(load_checkpoint(src, kind="state"))
    atomic_torch_save(portable, dst)
    return portable[REPLAY_DROPPED][-1]
