"""SAC-HER on panda-gym (a baseline of the paper; Table I hyper-parameters).

    python recipes/sac_her.py                       # Reach, 10 epochs, wandb offline
    python recipes/sac_her.py env.task=Push collector.epochs=200

Reads top to bottom: config, seeds, envs, agent, loss, collector, buffer, optimiser, trainer
and its hooks, train. SAC (Haarnoja et al. 2018, "v2": twin Q, no value network, automatic
entropy tuning with target entropy -dim(A)) on HER-relabelled batches. The actor is a
goal-conditioned ``ProbabilisticActor`` (TanhNormal over the action box) sharing the critics'
input normaliser. SAC explores by sampling its own policy: the collector runs the actor
itself (no ``ExplorationNoise``); evaluation, and every attack, use its deterministic action
``tanh(mean)`` (``ExplorationType.DETERMINISTIC``). Actor, twin critics and temperature are
updated every learning step from one Adam with a parameter group each.
"""
from __future__ import annotations

import sys
from pathlib import Path

import torch
from torchrl.objectives import SACLoss

from rgcrl_trl.config import ConfigError, load_config, validate
from rgcrl_trl.models import make_actor_critic, make_sac_actor, model_hidden
from rgcrl_trl.objectives.target_update import PolyakUpdate
from rgcrl_trl.pipeline import (make_buffer, make_collector, make_envs, make_trainer,
                                make_value_estimator, register_standard_hooks, setup_run, train,
                                cli, trainable)
from rgcrl_trl.steppers import SummedLossStepper

CONFIG = Path(__file__).with_name("config_sac_her.yaml")


def validate_sac(cfg):
    """:func:`validate` plus the ``sac`` section."""
    validate(cfg)
    s = cfg.sac
    if not s.lr_alpha > 0:
        raise ConfigError(f"sac.lr_alpha={s.lr_alpha!r} is invalid: must be > 0")
    if not 0 < s.min_alpha <= s.alpha_init <= s.max_alpha:
        raise ConfigError(f"sac.alpha_init={s.alpha_init!r} is invalid: need "
                          f"0 < sac.min_alpha <= sac.alpha_init <= sac.max_alpha")
    if s.target_entropy != "auto" and not isinstance(s.target_entropy, (int, float)):
        raise ConfigError(f"sac.target_entropy={s.target_entropy!r} is invalid: "
                          f"'auto' or a number")
    if cfg.optim.action_l2 != 0:
        raise ConfigError(f"optim.action_l2={cfg.optim.action_l2!r} is invalid for SAC-HER: must "
                          f"be 0 (the penalty is for deterministic actors: TD3-HER, RDDPG-HER, RGCRL)")
    if not s.scale_lb > 0:
        raise ConfigError(f"sac.scale_lb={s.scale_lb!r} is invalid: must be > 0")
    return cfg


def main(overrides=None):
    # 1. config, seeds, run directory, logger
    cfg = validate_sac(load_config(CONFIG, overrides))
    run_dir, logger = setup_run(cfg, "sac_her")

    # 2. envs, agent: stochastic goal-conditioned actor on the critic's shared normaliser
    env, eval_env = make_envs(cfg)
    hidden = model_hidden(cfg)
    _, critic, normalizer = make_actor_critic(env, hidden=hidden)  # its deterministic actor: unused
    actor = make_sac_actor(env, normalizer, hidden=hidden, scale_lb=cfg.sac.scale_lb)

    # 3. loss: twin soft Q (clipped double-Q), reparameterised actor, temperature (alpha)
    loss = SACLoss(actor, critic, num_qvalue_nets=2, loss_function="l2",
                   alpha_init=cfg.sac.alpha_init, min_alpha=cfg.sac.min_alpha,
                   max_alpha=cfg.sac.max_alpha, target_entropy=cfg.sac.target_entropy,
                   action_spec=env.full_action_spec["action"])
    make_value_estimator(cfg, loss)
    target_update = PolyakUpdate(loss, tau=cfg.optim.tau)   # SoftUpdate, less Python per step

    # 4. collector (one whole episode per batch, the sampling actor), HER buffer of episodes
    collector = make_collector(cfg, env, actor, normalizer)
    buffer = make_buffer(cfg, env)

    # 5. optimiser: one Adam, a learning rate per network; every loss_* term each step
    optimizer = torch.optim.Adam([
        {"params": trainable(loss.actor_network_params), "lr": cfg.optim.lr_actor},
        {"params": trainable(loss.qvalue_network_params), "lr": cfg.optim.lr_critic},
        {"params": [loss.log_alpha], "lr": cfg.sac.lr_alpha},
    ], fused=True)
    stepper = SummedLossStepper(optimizer)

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
