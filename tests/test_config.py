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
