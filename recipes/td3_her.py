"""TD3-HER on panda-gym (the paper's first baseline; Table I hyper-parameters).

    python recipes/td3_her.py                       # Reach, 10 epochs, wandb offline
    python recipes/td3_her.py env.task=Push collector.epochs=200 logger.mode=online

Reads top to bottom: config, seeds, envs, agent, loss, collector, buffer, optimisers,
trainer and its hooks, train. Each epoch is 50 episodes; after each episode the trainer
runs L = collector.learning_steps learning steps (Algorithm 2's loop structure). With an
``attack`` section (``config_td3_her.yaml`` has none) nothing changes in training.
"""
from __future__ import annotations

import sys
from pathlib import Path

from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

from rgcrl_trl.config import load_config, validate
from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
from rgcrl_trl.objectives.target_update import PolyakUpdate
from rgcrl_trl.pipeline import (make_agent, make_buffer, make_collector, make_envs,
                                make_td3_optimizers, make_trainer, make_value_estimator,
                                register_standard_hooks, setup_run, td3_loss_kwargs, train, cli)

CONFIG = Path(__file__).with_name("config_td3_her.yaml")


def main(overrides=None):
    # 1. config, seeds, run directory, logger
    cfg = validate(load_config(CONFIG, overrides))
    run_dir, logger = setup_run(cfg, "td3_her")

    # 2. envs, agent: goal-conditioned actor, critic (twinned by the loss), shared normaliser
    env, eval_env = make_envs(cfg)
    actor, critic, normalizer, behaviour = make_agent(cfg, env)

    # 3. loss: clipped double-Q with target policy smoothing (Eq. 14-17), L2 critic loss
    #    (TorchRL's TD3Loss, its twin critics evaluated as one stacked network)
    loss = GoalConditionedTD3Loss(actor, critic, loss_function="l2", **td3_loss_kwargs(cfg, env))
    make_value_estimator(cfg, loss)
    target_update = PolyakUpdate(loss, tau=cfg.optim.tau)   # SoftUpdate, less Python per step

    # 4. collector (one whole episode per batch), replay buffer of episodes + HER
    collector = make_collector(cfg, env, behaviour, normalizer)
    buffer = make_buffer(cfg, env)

    # 5. optimisers: one per network; TD3's delayed actor update
    optim_actor, optim_critic = make_td3_optimizers(cfg, loss)
    stepper = TD3OptimizationStepper(optim_actor, optim_critic,
                                     policy_update_delay=cfg.optim.policy_delay)

    # 6. trainer and hooks
    trainer = make_trainer(cfg, collector, loss, stepper, logger)
    run = register_standard_hooks(
        trainer, cfg, eval_env=eval_env, actor=actor, normalizer=normalizer, buffer=buffer,
        target_update=target_update, run_dir=run_dir, logger=logger,
        modules={"loss": loss, "stepper": stepper})

    # 7. train
    train(trainer)  # stops cleanly on SIGINT / SIGTERM (state.pt, resume=true)
    return run


if __name__ == "__main__":
    sys.exit(cli(main, sys.argv[1:]))
