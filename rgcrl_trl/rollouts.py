"""Test episodes (paper, Sec. IV-B-3, Fig. 4): success rate, clean or under attack.

``evaluate_policy(env, policy, episodes)`` rolls out ``episodes`` whole episodes with the
deterministic policy and returns the success rate, where an episode succeeds if
``("next", "is_success")`` is true at its *last* step (Table II's success rate).
``evaluate_under_attack`` wraps the env in ``TransformedEnv(env, ObservationAttack(...))``,
so the policy observes the perturbed state at every step (Fig. 4), and also reports the
robustness: Eq. 4 averaged over the steps of each episode.

What it does not do: it never attacks the goal, and it does not seed the env (the caller
does: the recipes' evaluations and :mod:`rgcrl_trl.protocol` re-seed it before each call).
"""
from __future__ import annotations

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rgcrl_trl.attacks import ObservationAttack

__all__ = ["DIVERGENCE_KEY", "evaluate_policy", "evaluate_under_attack"]


@torch.no_grad()
def evaluate_policy(env, policy, episodes: int, max_steps: int | None = None, *,
                    per_episode: bool = False) -> dict:
    """Success rate (and mean return) of ``policy`` over ``episodes`` episodes of ``env``.

    With ``per_episode=True`` the result also holds ``successes`` (one 0/1 float per
    episode), which pooled statistics over seeds x episodes need.
    """
    if not (isinstance(episodes, int) and episodes > 0):
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    steps = max_steps or getattr(env, "max_episode_steps", None) or 50
    successes, returns = [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            td = env.rollout(steps, policy, break_when_any_done=True)
            successes.append(bool(td["next", "is_success"][-1].item()))
            returns.append(float(td["next", "reward"].sum()))
    out = {
        "success_rate": sum(successes) / episodes,
        "return": sum(returns) / episodes,
        "episodes": episodes,
    }
    if per_episode:
        out["successes"] = [float(x) for x in successes]
    return out


DIVERGENCE_KEY = "policy_divergence"


@torch.no_grad()
def evaluate_under_attack(env, policy, attack, episodes: int, max_steps: int = 50, *,
                          per_episode: bool = False) -> dict:
    """Fig. 4's testing scheme: the policy observes ``s~ = attack(s)`` at every step.

    Returns the success rate (``is_success`` at the last step), the robustness (Eq. 4
    averaged over the steps of an episode, then over episodes; lower is more robust), and
    the per-episode standard deviations (Table II's ``+-``). With ``per_episode=True`` it
    also returns the lists ``successes`` and ``robustness_per_episode``.
    """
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
    out = {"success_rate": float(s.mean()), "success_std": float(s.std(unbiased=False)),
           "robustness": float(r.mean()), "robustness_std": float(r.std(unbiased=False))}
    if per_episode:
        out.update(successes=successes, robustness_per_episode=robustness)
    return out


