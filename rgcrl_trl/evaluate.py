"""Model testing (paper, Sec. IV-B-3, Fig. 4): run test episodes, report success.

``evaluate_policy(env, policy, episodes)`` rolls out ``episodes`` whole episodes with the
deterministic policy and returns the success rate, where an episode succeeds if
``("next", "is_success")`` is true at its *last* step (Table II's success rate). To test
under attack, pass an env wrapped in ``TransformedEnv(env, ObservationAttack(...))``: the
policy then observes the perturbed state at every step (Fig. 4).
"""
from __future__ import annotations

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type


@torch.no_grad()
def evaluate_policy(env, policy, episodes: int, max_steps: int | None = None) -> dict:
    """Success rate (and mean return) of ``policy`` over ``episodes`` episodes of ``env``."""
    if not (isinstance(episodes, int) and episodes > 0):
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    steps = max_steps or getattr(env, "max_episode_steps", None) or 50
    successes, returns = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(steps, policy, break_when_any_done=True)
            successes.append(bool(td["next", "is_success"][-1].item()))
            returns.append(float(td["next", "reward"].sum()))
    return {
        "success_rate": sum(successes) / episodes,
        "return": sum(returns) / episodes,
        "episodes": episodes,
    }


DIVERGENCE_KEY = "policy_divergence"


@torch.no_grad()
def evaluate_under_attack(env, policy, attack, episodes: int, max_steps: int = 50) -> dict:
    """Fig. 4's testing scheme: the policy observes ``s~ = attack(s)`` at every step.

    Returns the success rate (``is_success`` at the last step), the robustness (Eq. 4
    averaged over the steps of an episode, then over episodes; lower is more robust), and
    the per-episode standard deviations (Table II's ``+-``).
    """
    from torchrl.envs import TransformedEnv

    from rgcrl_trl.attacks import ObservationAttack

    if not (isinstance(episodes, int) and episodes > 0):
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    attacked = TransformedEnv(env, ObservationAttack(attack, divergence_key=DIVERGENCE_KEY))
    successes, robustness = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = attacked.rollout(max_steps, policy, break_when_any_done=True)
            successes.append(float(td["next", "is_success"][-1].item()))
            robustness.append(float(td[DIVERGENCE_KEY].mean()))
    s, r = torch.tensor(successes), torch.tensor(robustness)
    return {"success_rate": float(s.mean()), "success_std": float(s.std(unbiased=False)),
            "robustness": float(r.mean()), "robustness_std": float(r.std(unbiased=False))}


def load_policy(path, env=None):
    """Rebuild the deterministic actor of a recipe checkpoint: ``(actor, normalizer, config)``.

    The checkpoint is read with ``weights_only=True``. ``env`` (for the specs) defaults to
    ``make_env(config["env"]["task"])``.
    """
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic
    from rgcrl_trl.training import load_checkpoint

    ckpt = load_checkpoint(path)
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


def main(argv=None) -> dict:
    """``python -m rgcrl_trl.evaluate CHECKPOINT [--episodes 100] [--seed S] [--json OUT]``."""
    import argparse
    import json

    from rgcrl_trl.envs import make_env

    parser = argparse.ArgumentParser(prog="python -m rgcrl_trl.evaluate",
                                     description="Clean success rate of a recipe checkpoint.")
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=123_456, help="seed of the test env")
    parser.add_argument("--json", default=None, help="also write the result to this file")
    args = parser.parse_args(argv)
    actor, _, cfg = load_policy(args.checkpoint)
    steps = cfg["env"]["episode_steps"]
    env = make_env(cfg["env"]["task"], seed=args.seed, max_episode_steps=steps)
    result = {"checkpoint": args.checkpoint, "task": cfg["env"]["task"], "seed": args.seed,
              **evaluate_policy(env, actor, args.episodes, steps)}
    print(json.dumps(result))
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(result, fh, indent=2)
    return result


if __name__ == "__main__":
    main()
