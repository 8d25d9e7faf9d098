"""RDDPG-HER on panda-gym: DDPG + HER trained on adversarial observations (a baseline).

    python recipes/rddpg_her.py                     # Reach, 10 epochs, wandb offline
    python recipes/rddpg_her.py env.task=Push collector.epochs=200

Pattanaik et al. (2018)'s robust DDPG with the paper's budget: after each episode, L learning
steps; each samples a HER-relabelled batch, replaces the observation of a share
``rddpg.adv_prob`` of it by the critic attack's ``s~`` (argmin of ``Q(s, pi(s~||g), g)`` over
the ``attack`` section's L1 budget, ``rddpg.attack_steps`` steps), then takes one DDPG step
(critic and actor, TorchRL's ``DDPGLoss``) and a soft update of the target actor and critic.
Explores like TD3-HER (Gaussian + uniform action noise). Evaluated like every method, clean
and under the mixed attack.
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch

from rgcrl_trl.attacks.config import attack_from_config
from rgcrl_trl.config import ConfigError, load_config, validate
from rgcrl_trl.objectives.action_penalty import PenalisedDDPGLoss
from rgcrl_trl.objectives.rddpg import AdversarialObservations
from rgcrl_trl.objectives.target_update import PolyakUpdate
from rgcrl_trl.pipeline import (make_agent, make_buffer, make_collector, make_envs, make_trainer,
                                make_value_estimator, register_standard_hooks, setup_run, train,
                                cli, trainable)
from rgcrl_trl.steppers import SummedLossStepper

CONFIG = Path(__file__).with_name("config_rddpg_her.yaml")


def validate_rddpg(cfg):
    """:func:`validate` plus the ``rddpg`` section."""
    validate(cfg)
    p, steps = cfg.rddpg.adv_prob, cfg.rddpg.attack_steps
    if not (isinstance(p, (int, float)) and 0 <= p <= 1):
        raise ConfigError(f"rddpg.adv_prob={p!r} is invalid: must be in [0, 1]")
    if not (isinstance(steps, int) and not isinstance(steps, bool) and steps >= 1):
        raise ConfigError(f"rddpg.attack_steps={steps!r} is invalid: must be an int >= 1")
    if cfg.rddpg.attack_step_rule not in ("normalized", "paper"):
        raise ConfigError(f"rddpg.attack_step_rule={cfg.rddpg.attack_step_rule!r} is invalid: "
                          f"must be 'normalized' or 'paper'")
    return cfg


def main(overrides=None):
    # 1. config, seeds, run directory, logger
    cfg = validate_rddpg(load_config(CONFIG, overrides))
    run_dir, logger = setup_run(cfg, "rddpg_her")

    # 2. envs, agent: deterministic goal-conditioned actor, critic, normaliser, noisy behaviour
    env, eval_env = make_envs(cfg)
    actor, critic, normalizer, behaviour = make_agent(cfg, env)

    # 3. loss: DDPG with target actor and critic (soft-updated, tau = optim.tau); TorchRL's
    #    DDPGLoss, plus the optional action penalty (optim.action_l2, 0 by default)
    loss = PenalisedDDPGLoss(actor, critic, delay_actor=True, delay_value=True,
                             loss_function="l2", action_l2=cfg.optim.action_l2,
                             max_action=env.full_action_spec["action"].space.high)
    make_value_estimator(cfg, loss)
    target_update = PolyakUpdate(loss, tau=cfg.optim.tau)   # SoftUpdate, less Python per step

    # 4. adversarial training batches: the critic attack of Pattanaik et al. on the current
    #    actor and critic, the `attack` section's budget, a share adv_prob of each batch
    #    (its own step count and rule: rddpg.attack_steps, rddpg.attack_step_rule)
    attack = attack_from_config("critic", actor, {**cfg.attack,
                                                  "whitebox_steps": cfg.rddpg.attack_steps,
                                                  "step_rule": cfg.rddpg.attack_step_rule},
                                critic=critic, seed=cfg.env.seed)
    adversarial = AdversarialObservations(attack, cfg.rddpg.adv_prob, seed=cfg.env.seed)

    # 5. collector (one episode per batch), HER buffer of whole episodes
    collector = make_collector(cfg, env, behaviour, normalizer)
    buffer = make_buffer(cfg, env)

    # 6. optimiser: one Adam, a learning rate per network; critic and actor every step
    optimizer = torch.optim.Adam([
        {"params": trainable(loss.actor_network_params), "lr": cfg.optim.lr_actor},
        {"params": trainable(loss.value_network_params), "lr": cfg.optim.lr_critic},
    ], fused=True)
    stepper = SummedLossStepper(optimizer)

    # 7. trainer and hooks (the attack runs on every sampled, relabelled batch)
    trainer = make_trainer(cfg, collector, loss, stepper, logger)
    run = register_standard_hooks(
        trainer, cfg, eval_env=eval_env, actor=actor, normalizer=normalizer, buffer=buffer,
        target_update=target_update, run_dir=run_dir, logger=logger,
        modules={"loss": loss, "stepper": stepper, "adversarial": adversarial},
        optim_batch_ops=[adversarial])

    # 8. train
    train(trainer)  # stops cleanly on SIGINT / SIGTERM (state.pt, resume=true)
    return run


if __name__ == "__main__":
    sys.exit(cli(main, sys.argv[1:]))
