"""A learned adversary against a frozen victim (SA-MDP / SA-RL's optimal attack), by TD3.

    python recipes/adversary.py adversary.victim=models/Reach/td3_her_s0.pt collector.epochs=10
    python -m rgcrl_trl.evaluate models/Reach/td3_her_s0.pt \
        --attack learned:runs/adversary_Reach_s0/checkpoint.pt

The adversary observes the victim's clean ``(s, g)`` and outputs ``u in [-1, 1]^(2d)``; the
env (:class:`~rgcrl_trl.attacks.learned.AdversaryMDP`) turns it into a perturbation inside the
L1 balls of the ``attack`` section (times ``adversary.budget_scale``), lets the victim act on
the perturbed observation, and rewards the adversary with the victim's failure (+1 per step
not at the goal; ``adversary.reward=distance``: the victim's distance to the goal in units of
the success threshold, a shaped reward; ``adversary.reward=divergence``: the failure plus
``adversary.divergence_weight`` times the victim's Eq. 4 divergence at the step). Everything else is TD3-HER's recipe without hindsight relabelling: config,
seeds, envs, agent, loss, collector, buffer, optimisers, trainer, train. The per-epoch
evaluation ``eval/success_rate`` is the victim's success under the adversary (lower is a
stronger adversary).
"""
from __future__ import annotations

import sys
from pathlib import Path

from torchrl.envs import TransformedEnv
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

from rgcrl_trl.attacks.learned import (ADVERSARY_REWARDS, OUTPUT_MAPS, AdversaryMDP,
                                      AdversaryReward)
from rgcrl_trl.attacks.perturbation import PerturbationSet
from rgcrl_trl.policy_loading import load_policy
from rgcrl_trl.config import ConfigError, load_config, validate
from rgcrl_trl.envs import goal_reward_fn, make_env
from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
from rgcrl_trl.objectives.target_update import PolyakUpdate
from rgcrl_trl.pipeline import (eval_seed, make_agent, make_buffer, make_collector,
                                make_td3_optimizers, make_trainer, make_value_estimator,
                                register_standard_hooks, setup_run, td3_loss_kwargs, train, cli)

CONFIG = Path(__file__).with_name("config_adversary.yaml")


def validate_adversary(cfg):
    """:func:`validate` plus the ``adversary`` section; the task is the victim's."""
    validate(cfg)
    victim = cfg.adversary.victim
    if not victim or not Path(victim).is_file():
        raise ConfigError(f"adversary.victim={victim!r} is invalid: must name a policy file "
                          f"(models/<task>/<method>_s<seed>.pt) or a run's checkpoint.pt")
    scale = cfg.adversary.budget_scale
    if not scale > 0:
        raise ConfigError(f"adversary.budget_scale={scale!r} is invalid: must be > 0")
    if cfg.adversary.reward not in ADVERSARY_REWARDS:
        raise ConfigError(f"adversary.reward={cfg.adversary.reward!r} is invalid: must be one "
                          f"of {list(ADVERSARY_REWARDS)}")
    if cfg.adversary.output_map not in OUTPUT_MAPS:
        raise ConfigError(f"adversary.output_map={cfg.adversary.output_map!r} is invalid: must "
                          f"be one of {list(OUTPUT_MAPS)}")
    p = cfg.adversary.sharpness
    if not (isinstance(p, (int, float)) and 1 <= p <= 64):
        raise ConfigError(f"adversary.sharpness={p!r} is invalid: must be a number in [1, 64]")
    w = cfg.adversary.divergence_weight
    if isinstance(w, bool) or not (isinstance(w, (int, float)) and w > 0):
        raise ConfigError(f"adversary.divergence_weight={w!r} is invalid: must be a number > 0")
    if cfg.replay.relabel_ratio != 0:
        raise ConfigError(f"replay.relabel_ratio={cfg.replay.relabel_ratio!r} is invalid for an "
                          f"adversary: a relabelled goal would change the victim's task; must be 0")
    if cfg.optim.clip_target:
        raise ConfigError("optim.clip_target=true is invalid for an adversary: its bounds are "
                          "those of the {-1, 0} goal reward, and the adversary's reward is "
                          "another one; must be false")
    return cfg


def make_adversary_envs(cfg, victim):
    """``(train_env, eval_env, reward_fn)``: the victim's task wrapped in the adversary's MDP,
    and the adversary's reward (``adversary.reward``), which the env computes at each step."""
    P = PerturbationSet(cfg.attack.delta_m * cfg.adversary.budget_scale,
                        cfg.attack.delta_a * cfg.adversary.budget_scale)
    T = cfg.env.episode_steps
    envs = [make_env(cfg.env.task, seed=seed, max_episode_steps=T)
            for seed in (cfg.env.seed, eval_seed(cfg))]
    reward_fn = AdversaryReward(goal_reward_fn(envs[0]), cfg.adversary.reward,
                                divergence_weight=float(cfg.adversary.divergence_weight))
    out = {"output_map": cfg.adversary.output_map, "sharpness": float(cfg.adversary.sharpness)}
    return (*(TransformedEnv(e, AdversaryMDP(victim, P, reward_fn=reward_fn, **out))
              for e in envs), reward_fn)


def main(overrides=None):
    # 1. config (the task is the victim's), seeds, run directory, logger
    cfg = validate_adversary(load_config(CONFIG, overrides))
    victim, _, victim_cfg = load_policy(cfg.adversary.victim)
    if cfg.env.task != victim_cfg["env"]["task"]:
        raise ConfigError(f"env.task={cfg.env.task!r} is not the victim's task "
                          f"{victim_cfg['env']['task']!r}: pass env.task="
                          f"{victim_cfg['env']['task']}")
    run_dir, logger = setup_run(cfg, "adversary")

    # 2. the adversary's MDP around the frozen victim; the adversary's actor and critics
    env, eval_env, reward_fn = make_adversary_envs(cfg, victim)
    actor, critic, normalizer, behaviour = make_agent(cfg, env)

    # 3. TD3 (clipped double-Q, target smoothing), as TD3-HER
    loss = GoalConditionedTD3Loss(actor, critic, loss_function="l2", **td3_loss_kwargs(cfg, env))
    make_value_estimator(cfg, loss)
    target_update = PolyakUpdate(loss, tau=cfg.optim.tau)   # SoftUpdate, less Python per step

    # 4. collector and replay buffer (whole episodes, no relabelling: replay.relabel_ratio=0;
    #    the buffer keeps each reward as the adversary's env gave it: the "divergence" reward
    #    is not a function of the goals, so it could not be recomputed)
    collector = make_collector(cfg, env, behaviour)
    buffer = make_buffer(cfg, env, recompute_rewards=False)

    # 5. optimisers, TD3's delayed actor update
    optim_actor, optim_critic = make_td3_optimizers(cfg, loss)
    stepper = TD3OptimizationStepper(optim_actor, optim_critic,
                                     policy_update_delay=cfg.optim.policy_delay)

    # 6. trainer and hooks; eval/success_rate is the victim's success under the adversary
    trainer = make_trainer(cfg, collector, loss, stepper, logger)
    run = register_standard_hooks(
        trainer, cfg, eval_env=eval_env, actor=actor, normalizer=normalizer, buffer=buffer,
        target_update=target_update, run_dir=run_dir, logger=logger,
        modules={"loss": loss, "stepper": stepper})

    # 7. train
    train(trainer)
    return run


if __name__ == "__main__":
    sys.exit(cli(main, sys.argv[1:]))
