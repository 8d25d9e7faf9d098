"""Recipe configuration: a commented YAML file plus ``key.sub=value`` command-line overrides.

The style of TorchRL's sota-implementations (``python td3.py env.name=... optim.lr=...``),
with OmegaConf instead of Hydra (no working-directory changes, no extra dependency). An
override of a key that the YAML does not define fails with the list of valid keys, and
:func:`validate` checks values before any work starts.
"""
from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Sequence

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigAttributeError, ConfigKeyError


class ConfigError(ValueError):
    """A config field has a bad value; the message names the field and the allowed values."""


def _leaf_keys(cfg: DictConfig, prefix: str = "") -> list[str]:
    keys = []
    for k, v in cfg.items():
        name = f"{prefix}{k}"
        keys += _leaf_keys(v, name + ".") if isinstance(v, DictConfig) else [name]
    return keys


def _load_yaml(path: Path) -> DictConfig:
    """Load a YAML config; a top-level ``_base_: other.yaml`` is loaded first and extended."""
    cfg = OmegaConf.load(path)
    parent = cfg.pop("_base_", None)
    if parent is None:
        return cfg
    return OmegaConf.merge(_load_yaml(path.parent / parent), cfg)


#: protocol layers live in this folder beside the recipe configs: ``protocols/<name>.yaml``
PROTOCOL_DIR = "protocols"
#: the section of a protocol layer listing, per method, the layer's settings it skips
SKIP_FOR = "skip_for"


def protocols(config_path: str | Path) -> list[str]:
    """The training protocols a recipe config accepts: ``paper`` (its own defaults) and
    every ``protocols/<name>.yaml`` beside it."""
    folder = Path(config_path).parent / PROTOCOL_DIR
    return ["paper"] + sorted(p.stem for p in folder.glob("*.yaml"))


def _apply_protocol(base: DictConfig, config_path: Path, name) -> DictConfig:
    """Merge the protocol layer ``name`` onto ``base``.

    One layer serves every method: a top-level section that this method's config does not
    have (e.g. ``rgcac`` for TD3-HER) is skipped, and so are the settings the layer's
    ``skip_for`` section lists for this method (``skip_for: {sac_her: [optim.action_l2]}``:
    a term the method does not have keeps its own config's value); any other unknown key
    is an error. The method is read from the config's file name, ``config_<method>.yaml``."""
    if name == "paper":
        return base
    valid = protocols(config_path)
    if name not in valid:
        raise ConfigError(f"protocol={name!r} is invalid: must be one of {valid}")
    layer = OmegaConf.load(config_path.parent / PROTOCOL_DIR / f"{name}.yaml")
    skips = layer.pop(SKIP_FOR, None) or {}
    method = config_path.stem.removeprefix("config_")
    for key in skips.get(method, []):
        section, _, leaf = str(key).rpartition(".")
        parent = OmegaConf.select(layer, section) if section else layer
        if parent is None or leaf not in parent:
            raise ConfigError(f"protocol {name!r}: {SKIP_FOR}.{method} names {key!r}, which the "
                              f"layer does not set")
        parent.pop(leaf)
    for section in [k for k in layer if k not in base]:
        layer.pop(section)
    try:
        merged = OmegaConf.merge(base, layer)
    except (ConfigAttributeError, ConfigKeyError) as err:
        key = getattr(err, "full_key", None) or str(err).splitlines()[0]
        raise ConfigError(f"protocol {name!r} sets unknown config key {key!r}") from None
    merged.protocol = name
    return merged


def load_config(path: str | Path, overrides: Sequence[str] | None = None) -> DictConfig:
    """Load ``path`` and apply ``overrides`` (``["env.task=Push", ...]``; default: sys.argv).

    A ``protocol=<name>`` override (or the config's ``protocol`` field) first merges the
    layer ``protocols/<name>.yaml``; the other overrides then apply on top of it."""
    path = Path(path)
    base = _load_yaml(path)
    OmegaConf.set_struct(base, True)
    overrides = list(sys.argv[1:] if overrides is None else overrides)
    for item in overrides:
        if "=" not in item:
            raise ConfigError(f"override {item!r} is not of the form key=value")
    chosen = [item.split("=", 1)[1] for item in overrides if item.split("=", 1)[0] == "protocol"]
    if "protocol" in base:
        base = _apply_protocol(base, path, chosen[-1] if chosen else base.protocol)
        overrides = [item for item in overrides if item.split("=", 1)[0] != "protocol"]
    try:
        cfg = OmegaConf.merge(base, OmegaConf.from_dotlist(overrides))
    except (ConfigAttributeError, ConfigKeyError) as err:
        key = getattr(err, "full_key", None) or str(err).splitlines()[0]
        raise ConfigError(f"unknown config key {key!r}; valid keys: {_leaf_keys(base)}") from None
    for item in overrides:
        _check_type(item.split("=", 1)[0].lstrip("+"), base, cfg)
    return cfg


def _check_type(key: str, base: DictConfig, cfg: DictConfig) -> None:
    """An override keeps the default's kind: a finite number, an int, a bool, or a string."""
    default, value = OmegaConf.select(base, key), OmegaConf.select(cfg, key)
    if default is None or isinstance(default, DictConfig):
        return
    if isinstance(default, bool):
        _check(isinstance(value, bool), key, value, "must be true or false")
    elif isinstance(default, int):
        _check(isinstance(value, int) and not isinstance(value, bool), key, value,
               f"must be an integer (default {default})")
    elif isinstance(default, float):
        _check(isinstance(value, (int, float)) and not isinstance(value, bool)
               and math.isfinite(value), key, value, f"must be a finite number (default {default})")
    elif isinstance(default, str):
        _check(isinstance(value, str), key, value, f"must be a string (default {default!r})")


def _check(cond: bool, field: str, value, allowed: str) -> None:
    if not cond:
        raise ConfigError(f"{field}={value!r} is invalid: {allowed}")


def validate(cfg: DictConfig) -> DictConfig:
    """Check the fields shared by every recipe; raise :class:`ConfigError` on the first bad one."""
    from rgcrl_trl.envs import resolve_task
    from rgcrl_trl.her import STRATEGIES

    try:
        resolve_task(cfg.env.task)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"env.task: {err}") from None
    pos_int = "must be a positive integer"
    for field in ("env.episode_steps", "collector.epochs", "collector.episodes_per_epoch",
                  "replay.batch_size", "replay.buffer_transitions", "eval.episodes", "eval.final_episodes",
                  "eval.every_epochs"):
        v = OmegaConf.select(cfg, field)
        _check(isinstance(v, int) and not isinstance(v, bool) and v > 0, field, v, pos_int)
    v = cfg.env.get("grasp_start", 0.0)
    _check(isinstance(v, (int, float)) and not isinstance(v, bool) and 0 <= v <= 1,
           "env.grasp_start", v, "must be a share in [0, 1] (0: every episode from the normal reset)")
    L = cfg.collector.learning_steps
    _check(isinstance(L, int) and L >= 0, "collector.learning_steps", L, "must be an int >= 0")
    v = cfg.replay.refill_transitions
    _check(isinstance(v, int) and not isinstance(v, bool) and v >= 0, "replay.refill_transitions",
           v, "must be an int >= 0 (more than the buffer holds: refilled to full)")
    _check(0 <= cfg.replay.relabel_ratio <= 1, "replay.relabel_ratio", cfg.replay.relabel_ratio,
           "must be in [0, 1]")
    _check(cfg.replay.her_strategy in STRATEGIES, "replay.her_strategy", cfg.replay.her_strategy,
           f"must be one of {list(STRATEGIES)}")
    _check(cfg.collector.exploration_sigma >= 0, "collector.exploration_sigma",
           cfg.collector.exploration_sigma, "must be >= 0")
    _check(0 <= cfg.collector.random_action_prob <= 1, "collector.random_action_prob",
           cfg.collector.random_action_prob, "must be in [0, 1]")
    _check(0 < cfg.optim.gamma <= 1, "optim.gamma", cfg.optim.gamma, "must be in (0, 1]")
    _check(0 < cfg.optim.tau <= 1, "optim.tau", cfg.optim.tau, "must be in (0, 1]")
    for field in ("optim.lr_actor", "optim.lr_critic"):
        v = OmegaConf.select(cfg, field)
        _check(v > 0, field, v, "must be > 0")
    _check(cfg.optim.action_l2 >= 0, "optim.action_l2", cfg.optim.action_l2,
           "must be >= 0 (0: no action penalty, the paper's loss)")
    _check(cfg.logger.backend in ("wandb", "csv", "none"), "logger.backend", cfg.logger.backend,
           "must be one of ['wandb', 'csv', 'none']")
    _check(cfg.logger.mode in ("offline", "online"), "logger.mode", cfg.logger.mode,
           "must be 'offline' or 'online'")
    capacity = cfg.replay.buffer_transitions // cfg.env.episode_steps
    _check(capacity >= 1, "replay.buffer_transitions", cfg.replay.buffer_transitions,
           f"must hold at least one episode of env.episode_steps={cfg.env.episode_steps}")
    _check(cfg.replay.batch_size <= cfg.replay.buffer_transitions, "replay.batch_size",
           cfg.replay.batch_size,
           f"must not exceed replay.buffer_transitions={cfg.replay.buffer_transitions}")
    validate_attack(cfg.attack, "attack")
    _check(cfg.optim.on_nonfinite in ("raise", "skip"), "optim.on_nonfinite",
           cfg.optim.on_nonfinite, "must be 'raise' or 'skip'")
    v = cfg.checkpoint.every_epochs
    _check(isinstance(v, int) and not isinstance(v, bool) and v > 0, "checkpoint.every_epochs",
           v, pos_int)
    for field in ("resume", "checkpoint.keep_state", "eval.attacked", "logger.progress_bar",
                  "logger.video", "optim.clip_target"):
        v = OmegaConf.select(cfg, field)
        _check(isinstance(v, bool), field, v, "must be true or false")
    _check(isinstance(cfg.threads, int) and cfg.threads > 0, "threads", cfg.threads, pos_int)
    hidden = cfg.model.hidden
    _check(OmegaConf.is_list(hidden) and len(hidden) > 0
           and all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in hidden),
           "model.hidden", hidden, "must be a non-empty list of ints > 0, e.g. [256, 256]")
    return cfg


def validate_rgcrl(cfg: DictConfig) -> DictConfig:
    """:func:`validate` plus the RGCAC and attack sections."""
    validate(cfg)
    _check(cfg.rgcac.beta >= 0, "rgcac.beta", cfg.rgcac.beta, "must be >= 0")
    _check(cfg.rgcac.lr_lambda >= 0, "rgcac.lr_lambda", cfg.rgcac.lr_lambda,
           "must be >= 0 (0: lambda fixed at rgcac.lambda_init)")
    from rgcrl_trl.attacks import ATTACKS
    _check(cfg.rgcac.train_attack in ATTACKS and cfg.rgcac.train_attack != "critic",
           "rgcac.train_attack", cfg.rgcac.train_attack,
           f"must be an attack of the zoo that needs no critic: {sorted(set(ATTACKS) - {'critic'})}")
    _check(0 < cfg.rgcac.lambda_min <= cfg.rgcac.lambda_init <= cfg.rgcac.lambda_max,
           "rgcac.lambda_init", cfg.rgcac.lambda_init,
           "need 0 < rgcac.lambda_min <= rgcac.lambda_init <= rgcac.lambda_max")
    from rgcrl_trl.objectives.rgcac import ROBUST_GOALS
    _check(cfg.rgcac.get("robust_goals", "all") in ROBUST_GOALS, "rgcac.robust_goals",
           cfg.rgcac.get("robust_goals", "all"), f"must be one of {list(ROBUST_GOALS)}")
    return cfg


def validate_attack(section: DictConfig, name: str = "attack") -> DictConfig:
    """Budgets >= 0, omega in [0, 1], positive step counts."""
    for field in ("delta_m", "delta_a"):
        v = section[field]
        _check(isinstance(v, (int, float)) and v >= 0, f"{name}.{field}", v,
               "must be a number >= 0 (an L1 budget)")
    _check(0 <= section.omega <= 1, f"{name}.omega", section.omega, "must be in [0, 1]")
    for field in ("whitebox_steps", "blackbox_iterations"):
        v = section[field]
        _check(isinstance(v, int) and v >= 1, f"{name}.{field}", v, "must be an int >= 1")
    from rgcrl_trl.attacks.whitebox import STEP_RULES   # the white-box's own list
    _check(section.step_rule in STEP_RULES, f"{name}.step_rule", section.step_rule,
           f"must be one of {list(STEP_RULES)}")
    if "whitebox_restarts" in section:
        v = section.whitebox_restarts
        _check(isinstance(v, int) and not isinstance(v, bool) and v >= 1,
               f"{name}.whitebox_restarts", v, "must be an int >= 1")
    if "whitebox_candidates" in section:
        v = section.whitebox_candidates
        _check(isinstance(v, int) and not isinstance(v, bool) and v >= 1,
               f"{name}.whitebox_candidates", v, "must be an int >= 1")
    if "blackbox_candidates" in section:
        v = section.blackbox_candidates
        _check(isinstance(v, int) and not isinstance(v, bool) and v >= 1,
               f"{name}.blackbox_candidates", v, "must be an int >= 1")
    if "blackbox_surrogate" in section:
        from rgcrl_trl.attacks.blackbox import SURROGATES
        _check(section.blackbox_surrogate in SURROGATES, f"{name}.blackbox_surrogate",
               section.blackbox_surrogate, f"must be one of {list(SURROGATES)}")
    for field in ("eta", "xi", "ucb_beta", "step_size"):
        v = section[field]
        _check(v > 0, f"{name}.{field}", v, "must be > 0")
    return section
