"""``make_*`` factories shared by every recipe (TorchRL sota-implementations' utils.py style).

Each recipe differs only in its loss, its optimisation stepper and, for RGCRL, the loss-side
attack; everything else (run directory and logger, envs, agent, collector, HER buffer,
trainer, standard hooks) is built here from the shared config sections.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.envs import GymWrapper
from torchrl.trainers import TargetNetUpdaterHook, Trainer

from rgcrl_trl.collection import OverlappedCollector
from rgcrl_trl.config import ConfigError
from rgcrl_trl.envs import goal_reward_fn, make_env
from rgcrl_trl.attacks.config import make_mixed_attack  # noqa: F401 (recipes' import)
from rgcrl_trl.rollouts import evaluate_policy, evaluate_under_attack
from rgcrl_trl.her import make_her_replay_buffer
from rgcrl_trl.objectives.bounded_target import bound_value_targets, sparse_return_bounds
from rgcrl_trl.logger import cfg_to_dict, make_logger
from rgcrl_trl.resume import STOPPED, RunState, saved_wandb_id
from rgcrl_trl.run_files import CHECKPOINT_FILE, STATE_FILE, lock_run_dir, release_run_locks
from rgcrl_trl.training import (EpisodeReplay, EpochEvaluation, FinalArtifacts, NormalizerHook,
                                ReplayRefill, TrainLog)
from rgcrl_trl.safety import NonFiniteGuard, find_optimizers
from rgcrl_trl.trainer_access import (optim_count, registered_modules, run_shutdown_hooks,
                                      stop_requested)

EVAL_SEED_OFFSET = 10_000
#: recipes whose learner may run on another device (``device=cuda``)
DEVICE_RECIPES = ("td3_her", "rgcrl")
#: the overlapped collector's worker seeds its torch RNG (exploration noise) with env.seed + this
COLLECTOR_SEED_OFFSET = 20_000


def setup_run(cfg, method: str):
    """Threads, global seed, ``(run_dir, logger)`` for ``<out_dir>/<exp_name>``.

    Refuses, before any work, to resume a run without ``state.pt`` and to start a fresh run
    over a directory that already holds one (``state.pt`` or ``checkpoint.pt``), so nothing
    saved is overwritten, and a run that another process is training (``run_dir/.lock``)."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.env.seed)
    if learner_device(cfg).type != "cpu" and method not in DEVICE_RECIPES:   # fails before any work
        raise ConfigError(f"device={cfg.device!r}: the {method} recipe runs on the CPU only "
                          f"(device={cfg.device} is wired for {list(DEVICE_RECIPES)})")
    exp_name = cfg.logger.exp_name or f"{method}_{cfg.env.task}_s{cfg.env.seed}"
    run_dir = Path(cfg.logger.out_dir) / exp_name
    state, final = run_dir / STATE_FILE, run_dir / CHECKPOINT_FILE
    lock_run_dir(run_dir)   # released by train(), or by the OS when this process ends
    if cfg.resume:
        if not state.is_file():
            done = " (the run completed: its checkpoint.pt is there)" if final.is_file() else ""
            raise ConfigError(f"resume=true but there is no checkpoint to resume from: "
                              f"{str(state)!r} does not exist{done}")
        try:
            wandb_id = saved_wandb_id(run_dir)
        except ValueError as err:   # damaged, or not a state.pt: one line, not a traceback
            raise ConfigError(str(err)) from None
    else:
        if state.is_file() or final.is_file():
            raise ConfigError(f"{str(run_dir)!r} already holds a run ({state.name if state.is_file() else final.name}); "
                              "pass resume=true to continue it, or choose another "
                              "logger.exp_name / logger.out_dir")
        wandb_id = None
    return run_dir, make_logger(cfg, run_dir, exp_name, wandb_id=wandb_id)


def learner_device(cfg) -> torch.device:
    """``device``: where the networks, losses, optimisers and the replay buffer live; the
    envs and the collector stay on the CPU. Raises :class:`ConfigError` for a device string
    torch does not know or a CUDA device this machine does not have."""
    try:
        device = torch.device(cfg.device)
    except (RuntimeError, TypeError):
        raise ConfigError(f"device={cfg.device!r} is invalid: must be 'cpu', 'cuda' or "
                          f"'cuda:<index>'") from None
    if device.type not in ("cpu", "cuda"):
        raise ConfigError(f"device={cfg.device!r} is invalid: must be 'cpu', 'cuda' or "
                          f"'cuda:<index>'")
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device={cfg.device!r}: this torch ({torch.__version__}) sees no "
                          f"CUDA device; use device=cpu")
    return device


def eval_seed(cfg) -> int:
    """The test seed of a run: every evaluation (per epoch and final, clean and attacked)
    re-seeds the evaluation env with it, so that its figures depend on the weights and this
    seed only, not on how many evaluations came before or on a resume."""
    return int(cfg.env.seed) + EVAL_SEED_OFFSET


def train_env_kwargs(cfg) -> dict:
    """:func:`~rgcrl_trl.envs.make_env`'s arguments for the training env (in this process or
    in the overlapped collector's worker)."""
    return {"seed": cfg.env.seed, "max_episode_steps": cfg.env.episode_steps,
            "grasp_start": cfg.env.get("grasp_start", 0.0)}


def make_envs(cfg):
    """``(train_env, eval_env)``; the evaluation env has its own seed and always starts from
    panda-gym's reset (``env.grasp_start`` applies to the training env only). Both simulate
    on the CPU; the evaluation env hands its tensors over on ``device`` (the actor's)."""
    T = cfg.env.episode_steps
    env = make_env(cfg.env.task, **train_env_kwargs(cfg))
    eval_env = make_env(cfg.env.task, seed=eval_seed(cfg), max_episode_steps=T,
                        device=learner_device(cfg))
    return env, eval_env


def make_agent(cfg, env):
    """``(actor, critic, normalizer, behaviour)``: goal-conditioned deterministic actor, critic
    (twinned by the loss), shared input normaliser, and the collector's noisy policy."""
    from rgcrl_trl.models import make_actor_critic, make_exploration_policy, model_hidden

    actor, critic, normalizer = make_actor_critic(env, hidden=model_hidden(cfg))
    behaviour = make_exploration_policy(actor, env, cfg.collector.exploration_sigma,
                                        cfg.collector.random_action_prob)
    device = learner_device(cfg)
    for module in (behaviour, critic, normalizer):   # (the normaliser is no submodule)
        module.to(device)
    return actor, critic, normalizer, behaviour


def total_frames(cfg) -> int:
    return cfg.collector.epochs * cfg.collector.episodes_per_epoch * cfg.env.episode_steps


def make_collector(cfg, env, policy, normalizer=None):
    """One whole episode per batch (``frames_per_batch = T``), so a batch is one buffer element.

    ``collector.overlap=false`` (default): torchrl's ``Collector`` on ``env``, in this process.
    ``collector.overlap=true``: an :class:`~rgcrl_trl.collection.OverlappedCollector`, whose
    worker process builds its own copy of the train env (the task, ``env.seed``) and runs a
    copy of ``policy`` and of its shared ``normalizer``, synced between episodes with a lag of
    one episode (the rule is in :mod:`rgcrl_trl.collection`)."""
    T = cfg.env.episode_steps
    if not cfg.collector.overlap:
        devices = {} if learner_device(cfg).type == "cpu" else {
            "env_device": "cpu", "policy_device": learner_device(cfg), "storing_device": "cpu"}
        return Collector(env, policy, frames_per_batch=T, total_frames=total_frames(cfg),
                         auto_register_policy_transforms=False, **devices)
    if not isinstance(env, GymWrapper):
        raise ConfigError(f"collector.overlap=true: the worker builds the train env with "
                          f"make_env, but this recipe collects on a {type(env).__name__}; "
                          f"use collector.overlap=false")
    return OverlappedCollector(
        functools.partial(make_env, cfg.env.task, **train_env_kwargs(cfg)),
        policy, frames_per_batch=T, total_frames=total_frames(cfg),
        seed=int(cfg.env.seed) + COLLECTOR_SEED_OFFSET,
        sync={} if normalizer is None else {"normalizer": normalizer})


def make_buffer(cfg, env, reward_fn=None, *, recompute_rewards: bool = True):
    """The HER buffer of whole episodes; it recomputes every sampled reward with
    ``reward_fn`` (default: the task's :class:`~rgcrl_trl.envs.GoalReward`), or, with
    ``recompute_rewards=False`` (only with ``replay.relabel_ratio=0``), keeps the rewards
    as collected."""
    if not recompute_rewards:
        if reward_fn is not None:
            raise ValueError("make_buffer: recompute_rewards=False keeps the collected rewards; "
                             "do not pass a reward_fn")
        if cfg.replay.relabel_ratio != 0:
            raise ConfigError(f"replay.relabel_ratio={cfg.replay.relabel_ratio!r} is invalid "
                              f"here: the rewards cannot be recomputed for a relabelled goal; "
                              f"must be 0")
    elif reward_fn is None:
        reward_fn = goal_reward_fn(env)
    return make_her_replay_buffer(reward_fn, episode_length=cfg.env.episode_steps,
                                  buffer_transitions=cfg.replay.buffer_transitions,
                                  batch_size=cfg.replay.batch_size,
                                  relabel_ratio=cfg.replay.relabel_ratio,
                                  strategy=cfg.replay.her_strategy,
                                  device=learner_device(cfg))


def trainable(params):
    """The tensors of a TensorDictParams that an optimiser should update."""
    return [p for p in params.values(True, True) if p.requires_grad]


def td3_loss_kwargs(cfg, env) -> dict:
    """The TD3Loss arguments every TD3-based recipe shares: twin critics, target smoothing,
    the optional action penalty."""
    return {"action_spec": env.full_action_spec["action"].to(learner_device(cfg)),
            "num_qvalue_nets": 2,
            "policy_noise": cfg.optim.policy_noise, "noise_clip": cfg.optim.noise_clip,
            "action_l2": cfg.optim.action_l2}


def make_value_estimator(cfg, loss):
    """TD(0) at ``optim.gamma`` for ``loss``; with ``optim.clip_target=true`` its targets are
    clamped to the sparse reward's return range ``[-1 / (1 - gamma), 0]``
    (:mod:`rgcrl_trl.objectives.bounded_target`)."""
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    if cfg.optim.clip_target:
        bound_value_targets(loss, *sparse_return_bounds(cfg.optim.gamma))
    return loss.value_estimator


def make_td3_optimizers(cfg, loss):
    """``(optim_actor, optim_critic)``: fused Adam on the loss's actor and critic parameters
    at Table I's rates."""
    return (torch.optim.Adam(trainable(loss.actor_network_params), lr=cfg.optim.lr_actor,
                             fused=True),
            torch.optim.Adam(trainable(loss.qvalue_network_params), lr=cfg.optim.lr_critic,
                             fused=True))


def make_trainer(cfg, collector, loss, stepper, logger) -> Trainer:
    """A torchrl Trainer running ``L = collector.learning_steps`` steps after each episode."""
    return Trainer(collector=collector, total_frames=total_frames(cfg), frame_skip=1,
                   optim_steps_per_batch=cfg.collector.learning_steps, loss_module=loss,
                   optimization_stepper=stepper, logger=logger, log_interval=0,
                   progress_bar=cfg.logger.progress_bar, auto_log_optim_steps=False)


@dataclass
class TrainingRun:
    """The hooks of one recipe run that its caller reads after training
    (:func:`register_standard_hooks` builds them; a recipe's ``main`` returns this)."""

    #: the per-epoch evaluation: its ``policy``, curve (``history``) and timings
    evaluation: EpochEvaluation
    #: ``state.pt``: saving, restoring, and where the replay buffer was dropped
    run_state: RunState
    #: ``checkpoint.pt`` and ``summary.json`` of a completed run
    final_artifacts: FinalArtifacts

    @property
    def completed(self) -> bool:
        """Whether the run trained all its env steps and wrote its final artifacts (``False``
        for a run a signal stopped: it resumes from ``state.pt``)."""
        return self.final_artifacts.completed


def register_standard_hooks(trainer, cfg, *, eval_env, actor, normalizer, buffer, target_update,
                            run_dir, logger, modules: dict, optim_batch_ops=()):
    """Normaliser, HER replay, (recipe-specific ``optim_batch_ops`` on each sampled batch, e.g.
    the loss-side attack), target update after every learning step (Eq. 18), train/eval
    logging, evaluation (clean, and with ``eval.attacked`` under the mixed attack of the
    ``attack`` section), non-finite checks (``optim.on_nonfinite``), ``state.pt`` every
    ``checkpoint.every_epochs`` epochs and on SIGINT/SIGTERM, and the final checkpoint +
    summary. With ``resume=true`` the run's ``state.pt`` is loaded here, after every module is
    registered. Returns the run's :class:`TrainingRun`."""
    T = cfg.env.episode_steps
    extra_eval = attacked_eval(cfg, eval_env, cfg.attack) if cfg.eval.attacked else None
    holders = [m for m in modules.values() if not isinstance(m, torch.nn.Module)]
    NonFiniteGuard(trainer.loss_module, find_optimizers(*holders),
                   mode=cfg.optim.on_nonfinite).register(trainer)  # first: sees raw batches
    NormalizerHook(normalizer).register(trainer)
    EpisodeReplay(buffer).register(trainer)
    generators = {}
    stepper_attack = getattr(modules.get("stepper"), "attack", None)   # RGCRL's loss-side attack
    if isinstance(getattr(stepper_attack, "generator", None), torch.Generator):
        generators["stepper.attack"] = stepper_attack.generator
    for i, op in enumerate(optim_batch_ops):
        trainer.register_op("process_optim_batch", op)
        if hasattr(op, "state_dict"):
            trainer.register_module(f"optim_batch_op{i}", op)
        for j, holder in enumerate((op, getattr(op, "attack", None))):  # the hook's, its attack's
            generator = getattr(holder, "generator", None)
            if isinstance(generator, torch.Generator):
                generators[f"optim_batch_op{i}.{j}"] = generator
    trainer.register_op("post_optim", TargetNetUpdaterHook(target_update))
    train_log = TrainLog()
    train_log.register(trainer)
    evaluation = EpochEvaluation(eval_env, actor, episodes=cfg.eval.episodes, episode_steps=T,
                                 episodes_per_epoch=cfg.collector.episodes_per_epoch,
                                 every_epochs=cfg.eval.every_epochs, extra=extra_eval,
                                 progress_path=run_dir / "progress.json",
                                 train_metrics=lambda: dict(train_log.last),
                                 seed=eval_seed(cfg))
    evaluation.register(trainer)
    envs = {"eval": eval_env}
    if not isinstance(trainer.collector, OverlappedCollector):   # (its worker's env is saved
        envs = {"train": trainer.collector.env, **envs}          # in the collector's state)
    run_state = RunState(run_dir, cfg_to_dict(cfg),
                         every_episodes=cfg.checkpoint.every_epochs * cfg.collector.episodes_per_epoch,
                         envs=envs,
                         generators=generators, logger=logger)
    run_state.register(trainer)  # after the evaluation: a saved epoch includes its evaluation
    ReplayRefill(buffer, cfg.replay.refill_transitions, episode_steps=T,
                 drops=lambda: run_state.replay_dropped).register(trainer)

    def final_eval():
        eval_env.set_seed(eval_seed(cfg))
        out = evaluate_policy(eval_env, actor, cfg.eval.final_episodes, T)
        for prefix, fn in (extra_eval or {}).items():
            out.update({f"{prefix}/{k}": v for k, v in fn(actor, cfg.eval.final_episodes).items()})
        if cfg.logger.get("video", False):    # one clean + attacked episode, to the logger
            from rgcrl_trl.video import final_video
            video = final_video(cfg, actor, normalizer, run_dir, logger, seed=eval_seed(cfg))
            print(f"[video] {video['video']} (wandb: {video['logged']})", flush=True)
        return out

    final = FinalArtifacts(
        run_dir, cfg_to_dict(cfg), modules={"actor": actor, "normalizer": normalizer, **modules},
        evaluation=evaluation, final_eval=final_eval,
        counters=lambda: {"collected_frames": trainer.collected_frames,
                          "optim_steps": optim_count(trainer)},
        logger=logger, total_frames=total_frames(cfg), keep_state=cfg.checkpoint.keep_state,
        drops=lambda: run_state.replay_dropped,
    )
    final.register(trainer)
    if "stepper" in modules and "optimization_stepper" not in registered_modules(trainer):
        trainer.register_module("optimization_stepper", modules["stepper"])
    if cfg.resume:
        run_state.restore()
        print(f"[resume] {run_dir / STATE_FILE}: {trainer.collected_frames} of "
              f"{total_frames(cfg)} env steps done", flush=True)
    return TrainingRun(evaluation=evaluation, run_state=run_state, final_artifacts=final)


def cli(main, argv) -> int:
    """A recipe's ``__main__``: ``main(argv)`` returns the :class:`TrainingRun`; exit 0 when
    the run completed, 3 when a signal stopped it (resume with ``resume=true``), 2 with a
    one-line ``error: ...`` for a bad config."""
    import sys

    try:
        run = main(argv)
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0 if run.completed else STOPPED


def train(trainer) -> bool:
    """``trainer.train()``, stopping cleanly on SIGINT / SIGTERM: the current episode's
    learning steps finish, ``state.pt`` is written, and the run can be resumed. Returns
    whether the run completed."""
    try:
        if trainer.collected_frames >= trainer.total_frames:  # resumed after its last episode
            run_shutdown_hooks(trainer)  # final evaluation, checkpoint.pt, summary.json
            return True
        with trainer.stop_on_signal():
            trainer.train()
        return not stop_requested(trainer)
    finally:
        if isinstance(trainer.collector, OverlappedCollector):
            trainer.collector.shutdown()   # (a resumed, finished run never started it)
        release_run_locks()


def attacked_eval(cfg, eval_env, attack_section, seed_offset: int = 1):
    """``{"eval_attacked": fn(policy, episodes)}``: success and robustness under the mixed
    attack (Fig. 4), on the evaluation env, with its own seeded attack."""
    def fn(policy, episodes):
        eval_env.set_seed(eval_seed(cfg))   # the clean evaluation's episodes, attacked
        attack = make_mixed_attack(attack_section, policy, seed=cfg.env.seed + seed_offset)
        return evaluate_under_attack(eval_env, policy, attack, episodes, cfg.env.episode_steps)

    return {"eval_attacked": fn}
