"""``model.hidden``: the actor's and critics' hidden layers, from the config to the saved
run and back (a released or saved policy is rebuilt with the sizes it was trained with)."""
from pathlib import Path

import pytest
import torch
from torch import nn

from rgcrl_trl.config import ConfigError, load_config, validate
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import HIDDEN, model_hidden
from rgcrl_trl.pipeline import make_agent
from rgcrl_trl.policy_loading import load_agent, load_policy
from test_recipes import assert_final_is_what_the_policy_scores, load_recipe

CONFIG = Path(__file__).resolve().parents[1] / "recipes" / "config_td3_her.yaml"


def linear_sizes(module):
    return [(m.in_features, m.out_features) for m in module.modules() if isinstance(m, nn.Linear)]


def test_default_is_table_one_and_old_configs_read_as_it():
    assert model_hidden(load_config(CONFIG, [])) == HIDDEN == (256, 256)
    assert model_hidden({"env": {"task": "Reach"}}) == HIDDEN   # a config saved before the field


@pytest.mark.parametrize("bad", ["[]", "[0,256]", "[256,-1]", "[256,1.5]", "[true]"])
def test_bad_hidden_sizes_are_named(bad):
    with pytest.raises(ConfigError, match=r"model.hidden=.*non-empty list of ints > 0"):
        validate(load_config(CONFIG, [f"model.hidden={bad}"]))


def test_make_agent_builds_the_configured_layers():
    cfg = validate(load_config(CONFIG, ["model.hidden=[16,8,4]"]))
    env = make_env("Reach", seed=0)
    actor, critic, _, _ = make_agent(cfg, env)
    obs = env.observation_spec["observation"].shape[-1]
    goal = env.observation_spec["desired_goal"].shape[-1]
    act = env.full_action_spec["action"].shape[-1]
    assert linear_sizes(actor) == [(obs + goal, 16), (16, 8), (8, 4), (4, act)]
    assert linear_sizes(critic) == [(obs + goal + act, 16), (16, 8), (8, 4), (4, 1)]


RUN = ["collector.epochs=1", "collector.episodes_per_epoch=1", "collector.learning_steps=2",
       "eval.final_episodes=1", "eval.episodes=1", "replay.batch_size=16",
       "logger.progress_bar=false", "threads=1", "logger.backend=none",
       "logger.exp_name=run", "model.hidden=[8,8,8]"]


@pytest.mark.slow
@pytest.mark.parametrize("method", ["td3_her", "sac_her"])
def test_a_run_with_three_hidden_layers_saves_and_reloads_them(method, tmp_path):
    load_recipe(method).main([*RUN, f"logger.out_dir={tmp_path}"])
    run = tmp_path / "run"
    actor, _, cfg = load_policy(run / "checkpoint.pt")
    assert cfg["model"]["hidden"] == [8, 8, 8]
    assert [out for _, out in linear_sizes(actor)][:3] == [8, 8, 8] and len(linear_sizes(actor)) == 4
    _, critic, _, _ = load_agent(run / "checkpoint.pt")
    assert [out for _, out in linear_sizes(critic)] == [8, 8, 8, 1]
    assert_final_is_what_the_policy_scores(run, actor)   # the reloaded actor is the trained one
    assert torch.isfinite(next(critic.parameters())).all()
