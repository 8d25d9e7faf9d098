"""TD3-HER on panda-gym (the paper's first baseline; Table I hyper-parameters).

    python recipes/td3_her.py                       # Reach, 10 epochs, wandb offline
    python recipes/td3_her.py env.task=Push collector.epochs=200 logger.mode=online

Reads top to bottom: config, seeds, envs, agent, loss, collector, buffer, optimisers,
trainer and its hooks, train. Each epoch is 50 episodes; after each episode the trainer
runs L = collector.learning_steps learning steps (Algorithm 2's loop structure).
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch
from torchrl.collectors import Collector
from torchrl.objectives import SoftUpdate, TD3Loss
from torchrl.trainers import TargetNetUpdaterHook, Trainer
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

from rgcrl_trl.config import load_config, validate
from rgcrl_trl.envs import goal_reward_fn, make_env
from rgcrl_trl.evaluate import evaluate_policy
from rgcrl_trl.her import make_her_replay_buffer
from rgcrl_trl.models import make_actor_critic, make_exploration_policy
from rgcrl_trl.training import (EpisodeReplay, EpochEvaluation, FinalArtifacts, NormalizerHook,
                                TrainLog, cfg_to_dict, make_logger)

CONFIG = Path(__file__).with_name("config_td3_her.yaml")


def main(overrides=None):
    # 1. config, seeds, run directory, logger
    cfg = validate(load_config(CONFIG, overrides))
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.env.seed)
    exp_name = cfg.logger.exp_name or f"td3_her_{cfg.env.task}_s{cfg.env.seed}"
    run_dir = Path(cfg.logger.out_dir) / exp_name
    logger = make_logger(cfg, run_dir, exp_name)

    # 2. envs: one for collection, one for evaluation (its own seed)
    T = cfg.env.episode_steps
    env = make_env(cfg.env.task, seed=cfg.env.seed, max_episode_steps=T)
    eval_env = make_env(cfg.env.task, seed=cfg.env.seed + 10_000, max_episode_steps=T)

    # 3. agent: goal-conditioned actor, critic (twinned by the loss), shared input normaliser
    actor, critic, normalizer = make_actor_critic(env)
    behaviour = make_exploration_policy(actor, env, cfg.collector.exploration_sigma,
                                        cfg.collector.random_action_prob)

    # 4. loss: clipped double-Q with target policy smoothing (Eq. 14-17), L2 critic loss
    loss = TD3Loss(actor, critic, action_spec=env.full_action_spec["action"],
                   num_qvalue_nets=2, policy_noise=cfg.optim.policy_noise,
                   noise_clip=cfg.optim.noise_clip, loss_function="l2")
    loss.make_value_estimator(gamma=cfg.optim.gamma)
    target_update = SoftUpdate(loss, tau=cfg.optim.tau)

    # 5. collector: one whole episode per batch
    epochs, per_epoch = cfg.collector.epochs, cfg.collector.episodes_per_epoch
    total_frames = epochs * per_epoch * T
    collector = Collector(env, behaviour, frames_per_batch=T, total_frames=total_frames,
                          auto_register_policy_transforms=False)

    # 6. replay buffer of whole episodes + HER relabelling on sampling
    buffer = make_her_replay_buffer(goal_reward_fn(env), episode_length=T,
                                    buffer_transitions=cfg.replay.buffer_transitions,
                                    batch_size=cfg.replay.batch_size,
                                    relabel_ratio=cfg.replay.relabel_ratio,
                                    strategy=cfg.replay.her_strategy)

    # 7. optimisers: one per network; TD3's delayed actor update
    optim_actor = torch.optim.Adam(loss.actor_network_params.values(True, True),
                                   lr=cfg.optim.lr_actor)
    optim_critic = torch.optim.Adam(loss.qvalue_network_params.values(True, True),
                                    lr=cfg.optim.lr_critic)
    stepper = TD3OptimizationStepper(optim_actor, optim_critic,
                                     policy_update_delay=cfg.optim.policy_delay)

    # 8. trainer and hooks
    trainer = Trainer(collector=collector, total_frames=total_frames, frame_skip=1,
                      optim_steps_per_batch=cfg.collector.learning_steps, loss_module=loss,
                      optimization_stepper=stepper, logger=logger, log_interval=0,
                      progress_bar=cfg.logger.progress_bar, auto_log_optim_steps=False)
    NormalizerHook(normalizer).register(trainer)
    EpisodeReplay(buffer).register(trainer)
    trainer.register_op("post_optim", TargetNetUpdaterHook(target_update))  # every step (Eq. 18)
    TrainLog().register(trainer)
    evaluation = EpochEvaluation(eval_env, actor, episodes=cfg.eval.episodes, episode_steps=T,
                                 episodes_per_epoch=per_epoch, every_epochs=cfg.eval.every_epochs)
    evaluation.register(trainer)
    FinalArtifacts(
        run_dir, cfg_to_dict(cfg),
        modules={"actor": actor, "loss": loss, "normalizer": normalizer,
                 "optim_actor": optim_actor, "optim_critic": optim_critic},
        evaluation=evaluation,
        final_eval=lambda: evaluate_policy(eval_env, actor, cfg.eval.episodes, T),
        counters=lambda: {"collected_frames": trainer.collected_frames,
                          "optim_steps": trainer._optim_count},
        logger=logger,
    ).register(trainer)

    # 9. train
    trainer.train()
    return evaluation


if __name__ == "__main__":
    main(sys.argv[1:])
