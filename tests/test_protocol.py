"""Training protocols: ``protocol=tuned`` merges recipes/protocols/tuned.yaml for every method."""
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from rgcrl_trl.config import ConfigError, load_config, protocols

RECIPES = Path(__file__).resolve().parents[1] / "recipes"
LAYER = OmegaConf.to_container(OmegaConf.load(RECIPES / "protocols" / "tuned.yaml"))


def _leaves(d, prefix=""):
    for k, v in d.items():
        yield from _leaves(v, f"{prefix}{k}.") if isinstance(v, dict) else [(f"{prefix}{k}", v)]


@pytest.mark.parametrize("method", ["td3_her", "sac_her", "rddpg_her", "rgcrl"])
def test_tuned_layer_sets_its_values_for_every_method(method):
    paper = load_config(RECIPES / f"config_{method}.yaml", [])
    tuned = load_config(RECIPES / f"config_{method}.yaml", ["protocol=tuned"])
    assert paper.protocol == "paper" and tuned.protocol == "tuned"
    changed = 0
    skipped = set(LAYER.get("skip_for", {}).get(method, []))
    for key, value in _leaves(LAYER):
        if OmegaConf.select(paper, key.split(".")[0]) is None:
            continue  # a section this method does not have (skip_for among them)
        if key in skipped:   # a term this method does not have: its own value stays
            assert OmegaConf.select(tuned, key) == OmegaConf.select(paper, key), key
            continue
        assert OmegaConf.select(tuned, key) == value, key
        changed += OmegaConf.select(paper, key) != value
    assert changed > 0
    # everything the layer does not set keeps the paper's value
    layer_keys = {k for k, _ in _leaves(LAYER)}
    for key, value in _leaves(OmegaConf.to_container(paper)):
        if key not in layer_keys and key != "protocol":
            assert OmegaConf.select(tuned, key) == value, key


def test_command_line_overrides_apply_on_top_of_the_protocol():
    cfg = load_config(RECIPES / "config_rgcrl.yaml", ["replay.batch_size=2048", "protocol=tuned"])
    assert cfg.replay.batch_size == 2048 and cfg.optim.gamma == LAYER["optim"]["gamma"]


def test_unknown_protocol_is_named_with_the_valid_ones():
    assert protocols(RECIPES / "config_td3_her.yaml") == ["paper", "tuned"]
    with pytest.raises(ConfigError, match=r"protocol='fast' is invalid.*'paper', 'tuned'"):
        load_config(RECIPES / "config_td3_her.yaml", ["protocol=fast"])


def test_a_layer_with_an_unknown_key_is_refused(tmp_path):
    (tmp_path / "protocols").mkdir()
    (tmp_path / "config.yaml").write_text("protocol: paper\noptim:\n  gamma: 0.98\n")
    (tmp_path / "protocols" / "bad.yaml").write_text("optim:\n  gamma_typo: 0.9\n")
    with pytest.raises(ConfigError, match="gamma_typo"):
        load_config(tmp_path / "config.yaml", ["protocol=bad"])


def test_every_method_validates_under_the_tuned_protocol():
    """SAC-HER refuses a non-zero action penalty: the layer's skip_for leaves it at 0."""
    import sys
    sys.path.insert(0, str(RECIPES))
    import rddpg_her
    import sac_her
    from rgcrl_trl.config import validate, validate_rgcrl
    assert LAYER["optim"]["action_l2"] > 0 and "optim.action_l2" in LAYER["skip_for"]["sac_her"]
    sac = load_config(RECIPES / "config_sac_her.yaml", ["protocol=tuned"])
    assert sac.optim.action_l2 == 0 and sac.optim.gamma == LAYER["optim"]["gamma"]
    sac_her.validate_sac(sac)
    validate(load_config(RECIPES / "config_td3_her.yaml", ["protocol=tuned"]))
    validate_rgcrl(load_config(RECIPES / "config_rgcrl.yaml", ["protocol=tuned"]))
    rddpg_her.validate_rddpg(load_config(RECIPES / "config_rddpg_her.yaml", ["protocol=tuned"]))
    # the adversary collects in-process (its env wraps the victim): the layer leaves overlap off
    import adversary
    victim = RECIPES.parent / "models" / "Reach" / "td3_her_s0.pt"
    adv = load_config(RECIPES / "config_adversary.yaml", ["protocol=tuned", f"adversary.victim={victim}"])
    assert LAYER["collector"]["overlap"] is True and adv.collector.overlap is False
    assert adv.replay.batch_size == LAYER["replay"]["batch_size"]
    adversary.validate_adversary(adv)


def test_skip_for_must_name_a_setting_of_the_layer(tmp_path):
    (tmp_path / "protocols").mkdir()
    (tmp_path / "config_m.yaml").write_text("protocol: paper\noptim:\n  gamma: 0.98\n  tau: 0.1\n")
    (tmp_path / "protocols" / "ok.yaml").write_text(
        "optim:\n  gamma: 0.9\n  tau: 0.5\nskip_for:\n  m: [optim.tau]\n  other: [optim.gamma]\n")
    cfg = load_config(tmp_path / "config_m.yaml", ["protocol=ok"])
    assert (cfg.optim.gamma, cfg.optim.tau) == (0.9, 0.1) and "skip_for" not in cfg
    (tmp_path / "protocols" / "bad.yaml").write_text(
        "optim:\n  gamma: 0.9\nskip_for:\n  m: [optim.tau]\n")
    with pytest.raises(ConfigError, match=r"skip_for.m names 'optim.tau', which the layer"):
        load_config(tmp_path / "config_m.yaml", ["protocol=bad"])
