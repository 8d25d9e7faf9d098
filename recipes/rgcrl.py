"""RGCRL on panda-gym: Algorithm 2 of He & Lv (2023), end to end.

    python recipes/rgcrl.py                         # Reach, 10 epochs, wandb offline
    python recipes/rgcrl.py env.task=Push collector.epochs=200

After each episode, L learning steps: sample a batch, relabel it with HER (Eq. 10), run the
mixed attack on the relabelled batch (Eq. 3, 11: the perturbed trajectories use hindsight
goals), then a critic step (Eq. 14), an actor step (Eq. 25) and a dual step (Eq. 26) every
``optim.policy_delay`` critic steps, and a target update (Eq. 18). Every epoch it evaluates
the policy clean and under the mixed attack (success rate and robustness, Fig. 4-6).
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch

from rgcrl_trl.attacks.config import attack_from_config
from rgcrl_trl.config import load_config, validate_rgcrl
from rgcrl_trl.objectives.rgcac import RGCACLoss, RGCACOptimizationStepper
from rgcrl_trl.objectives.target_update import PolyakUpdate
from rgcrl_trl.pipeline import (make_agent, make_buffer, make_collector, make_envs,
                                make_td3_optimizers, make_trainer, make_value_estimator,
                                register_standard_hooks, setup_run, td3_loss_kwargs, train, cli)

CONFIG = Path(__file__).with_name("config_rgcrl.yaml")


def main(overrides=None):
    # 1. config, seeds, run directory, logger
    cfg = validate_rgcrl(load_config(CONFIG, overrides))
    run_dir, logger = setup_run(cfg, "rgcrl")

    # 2. envs, agent (goal-conditioned actor, critic twinned by the loss, shared normaliser)
    env, eval_env = make_envs(cfg)
    actor, critic, normalizer, behaviour = make_agent(cfg, env)

    # 3. loss: TD3 critics (Eq. 13-18) + robust actor (Eq. 24-25) + dual variable (Eq. 26)
    loss = RGCACLoss(actor, critic, **td3_loss_kwargs(cfg, env), beta=cfg.rgcac.beta,
                     lambda_init=cfg.rgcac.lambda_init, lambda_min=cfg.rgcac.lambda_min,
                     lambda_max=cfg.rgcac.lambda_max,
                     robust_goals=cfg.rgcac.get("robust_goals", "all"))
    make_value_estimator(cfg, loss)
    target_update = PolyakUpdate(loss, tau=cfg.optim.tau)   # SoftUpdate, less Python per step

    # 4. the loss-side attack (rgcac.train_attack: the mixed attack of Eq. 3 by default),
    #    writing loss.tensor_keys.perturbed_observation
    attack = attack_from_config(cfg.rgcac.train_attack, actor, cfg.attack, seed=cfg.env.seed,
                                normalizer=normalizer,
                                out_key=loss.tensor_keys.perturbed_observation)

    # 5. collector (one episode per batch), HER buffer of whole episodes
    collector = make_collector(cfg, env, behaviour, normalizer)
    buffer = make_buffer(cfg, env)

    # 6. optimisers (critic, actor, dual variable) and Algorithm 2's learning step, in order:
    #    attack -> critic -> (every policy_delay steps) actor -> lambda
    optim_actor, optim_critic = make_td3_optimizers(cfg, loss)
    optim_lambda = torch.optim.Adam([loss.log_lambda], lr=cfg.rgcac.lr_lambda, fused=True)
    stepper = RGCACOptimizationStepper(optim_actor, optim_critic, optim_lambda, attack=attack,
                                       policy_update_delay=cfg.optim.policy_delay)

    # 7. trainer and hooks (sample + HER relabel before each step, target update after it)
    trainer = make_trainer(cfg, collector, loss, stepper, logger)
    run = register_standard_hooks(
        trainer, cfg, eval_env=eval_env, actor=actor, normalizer=normalizer, buffer=buffer,
        target_update=target_update, run_dir=run_dir, logger=logger,
        modules={"loss": loss, "stepper": stepper})

    # 8. train
    train(trainer)  # stops cleanly on SIGINT / SIGTERM (state.pt, resume=true)
    return run


if __name__ == "__main__":
    sys.exit(cli(main, sys.argv[1:]))
