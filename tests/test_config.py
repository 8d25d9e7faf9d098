from pathlib import Path

import pytest

from rgcrl_trl.config import ConfigError, load_config, validate

CFG = Path(__file__).resolve().parents[1] / "recipes" / "config_td3_her.yaml"


def test_defaults_follow_table_one():
    cfg = validate(load_config(CFG, []))
    assert cfg.replay.batch_size == 256 and cfg.replay.buffer_transitions == 10**6
    assert cfg.optim.gamma == 0.98 and cfg.optim.tau == 0.005 and cfg.optim.policy_noise == 0.2
    assert cfg.optim.lr_actor == cfg.optim.lr_critic == 1e-3
    assert cfg.env.episode_steps == 50 and cfg.collector.episodes_per_epoch == 50
    assert cfg.logger.mode == "offline"


def test_overrides_apply():
    cfg = load_config(CFG, ["env.task=Push", "collector.epochs=200"])
    assert cfg.env.task == "Push" and cfg.collector.epochs == 200


@pytest.mark.parametrize("override, field", [
    (["env.task=Reech"], "env.task"),
    (["replay.relabel_ratio=1.2"], "replay.relabel_ratio"),
    (["replay.her_strategy=past"], "replay.her_strategy"),
    (["replay.batch_size=0"], "replay.batch_size"),
    (["replay.batch_size=512", "replay.buffer_transitions=100"], "replay.batch_size"),
    (["optim.gamma=1.5"], "optim.gamma"),
    (["logger.backend=tensorboard"], "logger.backend"),
    (["collector.random_action_prob=-0.1"], "collector.random_action_prob"),
])
def test_bad_values_name_the_field(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        validate(load_config(CFG, override))


def test_unknown_key_lists_valid_keys():
    with pytest.raises(ConfigError, match="unknown config key.*collector.learning_steps"):
        load_config(CFG, ["collector.learnin_steps=3"])
    with pytest.raises(ConfigError, match="key=value"):
        load_config(CFG, ["epochs"])


@pytest.mark.parametrize("override, field", [
    (["rgcac.robust_goals=relabelled"], "rgcac.robust_goals"),
    (["attack.step_rule=newton"], "attack.step_rule"),
    (["attack.whitebox_candidates=0"], "attack.whitebox_candidates"),
])
def test_bad_rgcrl_values_name_the_field(override, field):
    from rgcrl_trl.config import validate_rgcrl
    cfg_path = CFG.with_name("config_rgcrl.yaml")
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        validate_rgcrl(load_config(cfg_path, override))
    ok = {"rgcac.robust_goals": "desired", "attack.step_rule": "jacobian",
          "attack.whitebox_candidates": "4"}[field]
    validate_rgcrl(load_config(cfg_path, [f"{field}={ok}"]))
