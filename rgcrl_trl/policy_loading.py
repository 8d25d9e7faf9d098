"""Rebuilding a trained model from a file: a run's ``checkpoint.pt``, the ``state.pt`` of a
run in progress or stopped, or a released policy (:mod:`rgcrl_trl.export`).

Every file is read with ``torch.load(weights_only=True)``
(:func:`rgcrl_trl.run_files.load_checkpoint`); the networks are built anew by
:func:`rgcrl_trl.models.make_actor_critic` for the specs of the run's task, and their state
dicts loaded into them.
"""
from __future__ import annotations

from pathlib import Path

from rgcrl_trl.run_files import REPLAY_DROPPED, load_checkpoint


def load_policy_weights(path: str | Path) -> dict:
    """``{"config", "actor", "normalizer", "loss", "env_steps"}``: the state dicts of a run's
    networks and the env steps it was trained for (and ``"replay_dropped"`` where its replay
    buffer was dropped on the way), from its final ``checkpoint.pt``, from a
    released policy (no ``"loss"``) or from the ``state.pt`` of a run in progress or stopped
    (the networks as they are at that point: ``trainer.loss_module`` holds the actor's weights
    under ``actor_network_params.``). Read with ``weights_only=True``."""
    ckpt = load_checkpoint(path, kind=None)
    if ckpt.get("kind") == "policy":   # a released policy: actor and normaliser only
        return ckpt
    if ckpt.get("kind") != "state":    # a final checkpoint.pt: its counters hold the steps
        return {**ckpt, "env_steps": ckpt.get("counters", {}).get("collected_frames")}
    trainer = ckpt["trainer"]
    loss = trainer["loss_module"]
    prefix = "actor_network_params."
    actor = {k[len(prefix):]: v for k, v in loss.items() if k.startswith(prefix)}
    if not actor:
        raise ValueError(f"{str(path)!r}: its loss module holds no actor_network_params")
    return {"config": ckpt["config"], "actor": actor,
            "normalizer": trainer.get("normalizer", {}), "loss": loss,
            "env_steps": int(trainer["state"]["collected_frames"]),
            **({REPLAY_DROPPED: ckpt[REPLAY_DROPPED]} if ckpt.get(REPLAY_DROPPED) else {})}


def load_policy(path, env=None):
    """Rebuild the deterministic actor of a recipe checkpoint: ``(actor, normalizer, config)``.

    ``path`` is a finished run's ``checkpoint.pt`` or the ``state.pt`` of a run in progress or
    stopped (its current networks), read with ``weights_only=True``. ``env`` (for the specs)
    defaults to ``make_env(config["env"]["task"])``.
    """
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic, model_hidden

    ckpt = load_policy_weights(path)
    cfg = ckpt["config"]
    if env is None:
        env = make_env(cfg["env"]["task"], max_episode_steps=cfg["env"]["episode_steps"])
    hidden = model_hidden(cfg)
    actor, _, normalizer = make_actor_critic(env, hidden=hidden)
    if "sac" in cfg:  # SAC-HER: a stochastic actor, evaluated in its deterministic mode
        from rgcrl_trl.models import make_sac_actor
        actor = make_sac_actor(env, normalizer, hidden=hidden)
    actor.load_state_dict(ckpt["actor"])
    if normalizer is not None:
        normalizer.load_state_dict(ckpt["normalizer"])
    return actor, normalizer, cfg


def load_agent(path, env=None):
    """``(actor, critic, normalizer, config)`` of a recipe checkpoint or a run's ``state.pt``
    (``weights_only=True``): :func:`load_policy`'s actor and normaliser, and the first of the
    loss's twin critics (DDPG's only critic), which the critic attack needs.
    """
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic, model_hidden

    weights = load_policy_weights(path)
    if "loss" not in weights:
        raise ValueError(f"{str(path)!r} is a released policy: it holds no critic (the "
                         f"critic attack needs the run's checkpoint.pt or state.pt)")
    cfg = weights["config"]
    if env is None:
        env = make_env(cfg["env"]["task"], max_episode_steps=cfg["env"]["episode_steps"])
    actor, normalizer, cfg = load_policy(path, env)
    _, critic, _ = make_actor_critic(env, hidden=model_hidden(cfg))
    critic.module.__dict__["normalizer"] = normalizer  # share the loaded statistics
    loss_state = weights["loss"]
    prefix = "qvalue_network_params."  # TD3 / RGCAC / SAC: twin critics stacked on dim 0
    critic_state = {k[len(prefix):]: v[0] for k, v in loss_state.items() if k.startswith(prefix)}
    if not critic_state:  # DDPG (RDDPG-HER): one critic
        prefix = "value_network_params."
        critic_state = {k[len(prefix):]: v for k, v in loss_state.items() if k.startswith(prefix)}
    critic.load_state_dict(critic_state)
    return actor, critic, normalizer, cfg

