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
    actor.load_state_dict(ckpt["actor"])
    if normalizer is not None:
        normalizer.load_state_dict(ckpt["normalizer"])
    return actor, normalizer, cfg
