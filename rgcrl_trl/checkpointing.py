"""Checkpoint and resume: the files a run leaves in ``<out_dir>/<exp_name>/``.

* ``state.pt`` — everything a killed run needs to continue (:class:`RunState`): the trainer's
  state (networks, target networks, the loss's ``log_lambda``, the collector, the replay
  buffer's storage and cursor, the normaliser statistics, the evaluation curve, the counters
  of every registered hook, the optimisers through the stepper), torch's RNG, the attack
  generators, the envs' goal-sampler seed sequences and the wandb run id. Written every
  ``checkpoint.every_epochs`` epochs and when a run is stopped by SIGINT / SIGTERM; a run
  restarted with ``resume=true`` continues from it, and repeats the uninterrupted run exactly
  on CPU (tested).
* ``checkpoint.pt`` — the final state dicts (for evaluation), written once a run completes.
* a *portable state* (:func:`without_replay`, :func:`save_portable_state`) — a ``state.pt``
  less its replay buffer, a few MB instead of ~230 bytes per stored env step, small enough to
  carry off a machine that may not come back (e.g. committed). A run resumed from it goes on
  with the same weights, optimisers, counters and RNGs, but refills its buffer from empty
  (``replay.refill_transitions`` env steps without learning first,
  :class:`rgcrl_trl.training.ReplayRefill`): it is not the uninterrupted run, so the drop is
  recorded (``"replay_dropped"``), announced on resume, carried into later ``state.pt`` s and
  written into ``summary.json``.

Every file is written to ``<name>.tmp``, fsynced, then renamed over the old one, so a kill
during a write leaves the previous file intact; every file is read with
``torch.load(weights_only=True)``, so loading never executes code from it.
"""
from __future__ import annotations

import contextlib
import json
import os
import time
from pathlib import Path
from typing import Any

import torch
from torchrl.trainers import Trainer, TrainerHookBase

from rgcrl_trl.trainer_access import registered_modules, stop_requested

CHECKPOINT_FORMAT = 1
STATE_FILE = "state.pt"
#: exit status of a recipe (and of the sweep) whose run a signal stopped, state.pt written
STOPPED = 3
CHECKPOINT_FILE = "checkpoint.pt"
#: key of a state.pt (and summary.json) listing where its run's replay buffer was dropped
REPLAY_DROPPED = "replay_dropped"
#: fields a resumed run may change; any other difference from the saved config is refused
#: (``logger.out_dir``: the run is found by its directory, so a run directory moved, or
#: restored on another machine under another path, resumes from where it is now)
RESUMABLE_OVERRIDES = ("resume", "threads", "logger.progress_bar", "logger.out_dir",
                       "logger.video", "collector.epochs", "eval.final_episodes",
                       "checkpoint.every_epochs", "checkpoint.keep_state",
                       "replay.refill_transitions")


@contextlib.contextmanager
def atomic_open(path: str | Path):
    """A binary file handle on ``path.tmp``; on success fsync, then rename to ``path``: a reader
    never sees a partial file (on failure the tmp file is removed)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "wb") as fh:
            yield fh
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def atomic_torch_save(obj: Any, path: str | Path) -> None:
    """``torch.save`` through :func:`atomic_open`."""
    with atomic_open(path) as fh:
        torch.save(obj, fh)


def atomic_write_json(obj: Any, path: str | Path, indent: int = 2) -> None:
    """``json.dumps`` through :func:`atomic_open` (numbers of numpy/torch as floats)."""
    with atomic_open(path) as fh:
        fh.write(json.dumps(obj, indent=indent, default=float).encode())


class DamagedFileError(ValueError):
    """A file that is not a whole ``torch.save`` file (empty, cut short, a broken zip archive,
    as opposed to one holding an object ``weights_only`` refuses); the message says what to do."""


def load_checkpoint(path: str | Path, kind: str | None = "checkpoint") -> dict:
    """Load a ``checkpoint.pt`` (or, ``kind="state"``, a ``state.pt``; ``kind="policy"``, a
    released policy of :mod:`rgcrl_trl.export`; ``kind=None``: any) with
    ``weights_only=True``: never executes code from the file."""
    path = Path(path)
    what = kind or "checkpoint"
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {str(path)!r}")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # pickle.UnpicklingError and friends
        reason = (str(err).strip().splitlines() or [type(err).__name__])[0].split(". ")[0]
        if isinstance(err, EOFError) or "PytorchStreamReader" in str(err):
            raise DamagedFileError(
                f"{str(path)!r} is damaged (truncated?): delete it to start over, or restore "
                f"it from a copy ({reason})") from None
        raise ValueError(
            f"refusing to load {str(path)!r}: it is not a plain-weights {what} ({reason})"
        ) from None
    kinds = ("checkpoint", "state", "policy") if kind is None else (kind,)
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT \
            or ckpt.get("kind", "checkpoint") not in kinds:
        raise ValueError(f"{str(path)!r} is not an rgcrl-trl {' or '.join(kinds)} "
                         f"(format {CHECKPOINT_FORMAT})")
    return ckpt


def load_policy_weights(path: str | Path) -> dict:
    """``{"config", "actor", "normalizer", "loss", "env_steps"}``: the state dicts of a run's
    networks and the env steps it was trained for (and ``"replay_dropped"`` where its replay
    buffer was dropped on the way), from its final ``checkpoint.pt``, from a
    released policy (no ``"loss"``) or from the ``state.pt`` of a run in progress or stopped
    (the networks as they are at that point: ``trainer.loss_module`` holds the actor's weights
    under ``actor_network_params.``). Read with ``weights_only=True``."""
    ckpt = load_checkpoint(path, kind=None)
    if ckpt.get("kind") == "policy":   # a released policy: actor and normaliser only
        return ckpt
    if ckpt.get("kind") != "state":    # a final checkpoint.pt: its counters hold the steps
        return {**ckpt, "env_steps": ckpt.get("counters", {}).get("collected_frames")}
    trainer = ckpt["trainer"]
    loss = trainer["loss_module"]
    prefix = "actor_network_params."
    actor = {k[len(prefix):]: v for k, v in loss.items() if k.startswith(prefix)}
    if not actor:
        raise ValueError(f"{str(path)!r}: its loss module holds no actor_network_params")
    return {"config": ckpt["config"], "actor": actor,
            "normalizer": trainer.get("normalizer", {}), "loss": loss,
            "env_steps": int(trainer["state"]["collected_frames"]),
            **({REPLAY_DROPPED: ckpt[REPLAY_DROPPED]} if ckpt.get(REPLAY_DROPPED) else {})}


def load_policy(path, env=None):
    """Rebuild the deterministic actor of a recipe checkpoint: ``(actor, normalizer, config)``.

    ``path`` is a finished run's ``checkpoint.pt`` or the ``state.pt`` of a run in progress or
    stopped (its current networks), read with ``weights_only=True``. ``env`` (for the specs)
    defaults to ``make_env(config["env"]["task"])``.
    """
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic

    ckpt = load_policy_weights(path)
    cfg = ckpt["config"]
    if env is None:
        env = make_env(cfg["env"]["task"], max_episode_steps=cfg["env"]["episode_steps"])
    actor, _, normalizer = make_actor_critic(env)
    if "sac" in cfg:  # SAC-HER: a stochastic actor, evaluated in its deterministic mode
        from rgcrl_trl.models import make_sac_actor
        actor = make_sac_actor(env, normalizer)
    actor.load_state_dict(ckpt["actor"])
    if normalizer is not None:
        normalizer.load_state_dict(ckpt["normalizer"])
    return actor, normalizer, cfg


def load_agent(path, env=None):
    """``(actor, critic, normalizer, config)`` of a recipe checkpoint or a run's ``state.pt``
    (``weights_only=True``): :func:`load_policy`'s actor and normaliser, and the first of the
    loss's twin critics (DDPG's only critic), which the critic attack needs.
    """
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic

    weights = load_policy_weights(path)
    if "loss" not in weights:
        raise ValueError(f"{str(path)!r} is a released policy: it holds no critic (the "
                         f"critic attack needs the run's checkpoint.pt or state.pt)")
    cfg = weights["config"]
    if env is None:
        env = make_env(cfg["env"]["task"], max_episode_steps=cfg["env"]["episode_steps"])
    actor, normalizer, cfg = load_policy(path, env)
    _, critic, _ = make_actor_critic(env)
    critic.module.__dict__["normalizer"] = normalizer  # share the loaded statistics
    loss_state = weights["loss"]
    prefix = "qvalue_network_params."  # TD3 / RGCAC / SAC: twin critics stacked on dim 0
    critic_state = {k[len(prefix):]: v[0] for k, v in loss_state.items() if k.startswith(prefix)}
    if not critic_state:  # DDPG (RDDPG-HER): one critic
        prefix = "value_network_params."
        critic_state = {k[len(prefix):]: v for k, v in loss_state.items() if k.startswith(prefix)}
    critic.load_state_dict(critic_state)
    return actor, critic, normalizer, cfg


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
                "optim.clip_target": False}


def config_differences(saved: dict, current: dict) -> list[str]:
    """``key: saved -> current`` for every field that differs, except :data:`RESUMABLE_OVERRIDES`
    and the :data:`ADDED_FIELDS` that a saved config lacks and the current one has at their
    old behaviour."""
    a, b = _flatten(saved), _flatten(current)
    return [f"{k}: {a.get(k)!r} -> {b.get(k)!r}" for k in sorted(set(a) | set(b))
            if k not in RESUMABLE_OVERRIDES and a.get(k) != b.get(k)
            and not (k not in a and k in ADDED_FIELDS and b.get(k) == ADDED_FIELDS[k])]


def migrate_trainer_state(saved: dict, trainer: Trainer) -> dict:
    """Bring a ``state.pt`` trainer section written by an older rgcrl-trl to today's layout.

    Known change: in the older layout the dual step of Eq. 26 is a ``dual_variable_step``
    Trainer hook with its own optimiser state, and the loss-side attack an
    ``optim_batch_op0`` hook with a call counter; today both live in the RGCAC stepper
    (``optimizer_lambda``; the counter is the stepper's ``update_counter``).
    Anything else missing is reported by name rather than as a ``KeyError`` from inside
    torchrl.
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
        saved.pop("optim_batch_op0", None)   # LossSideAttack's counter: the stepper's own
    missing = sorted(set(current) - set(saved))
    if missing:
        raise ValueError(f"this state.pt has no saved state for {missing} (it was written by a "
                         f"different version of rgcrl-trl or a different recipe); it cannot be "
                         f"resumed with this code")
    return saved


#: generators saved under an older name (RunState.restore): new name -> old name
GENERATOR_ALIASES = {"stepper.attack": "optim_batch_op0.1"}


def saved_wandb_id(run_dir: str | Path) -> str | None:
    """The wandb run id stored in ``run_dir/state.pt`` (``None`` if there is none)."""
    path = Path(run_dir) / STATE_FILE
    if not path.is_file():
        return None
    return load_checkpoint(path, kind="state").get("wandb_id")


LOCK_FILE = ".lock"
_HELD_LOCKS: dict[Path, int] = {}   # run-dir lock file -> fd, for this process


def lock_run_dir(run_dir: str | Path) -> None:
    """Hold an exclusive lock on ``run_dir/.lock`` for this process, so that two processes
    never train (and write ``state.pt`` of) the same run.

    ``flock`` locks are released by the OS when the process ends, however it ends (SIGKILL
    included), so a killed run never leaves a stale lock. Taking it again in the process that
    holds it is a no-op; :func:`release_run_locks` gives it back. Raises ``ConfigError``
    naming the pid that holds it. A no-op where ``fcntl`` does not exist (Windows).
    """
    from rgcrl_trl.config import ConfigError

    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        return
    path = (Path(run_dir) / LOCK_FILE).resolve()
    if path in _HELD_LOCKS:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
        os.close(fd)
        raise ConfigError(f"{str(run_dir)!r} is being trained by another process (pid "
                          f"{holder}); wait for it to end, or stop it (SIGTERM) and pass "
                          f"resume=true") from None
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    _HELD_LOCKS[path] = fd


def release_run_locks() -> None:
    """Give back every run-dir lock this process holds."""
    while _HELD_LOCKS:
        _, fd = _HELD_LOCKS.popitem()
        os.close(fd)   # closing the descriptor releases its flock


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
