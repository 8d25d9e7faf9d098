"""The optional action penalty (optim.action_l2, the original HER code's): off by default, the
same term in every deterministic method's actor loss, refused where it does not apply."""
import pytest
import torch
from torchrl.objectives import DDPGLoss

from golden_learning_steps import batch
from rgcrl_trl.resume import config_differences
from rgcrl_trl.config import ConfigError, load_config, validate
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic
from rgcrl_trl.objectives.action_penalty import PenalisedDDPGLoss, check_action_l2
from rgcrl_trl.objectives.rgcac import RGCACLoss
from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
from rgcrl_trl.pipeline import td3_loss_kwargs
from test_recipes import ROOT, TINY, load_recipe

CFG = ROOT / "recipes" / "config_td3_her.yaml"


@pytest.fixture(scope="module")
def env():
    return make_env("PickAndPlace", seed=0)


def agent(env):
    torch.manual_seed(0)
    actor, critic, normalizer = make_actor_critic(env)
    normalizer.update(batch(env, 100, n=500))
    return actor, critic


def expected_penalty(actor, td, high):
    """mean over batch and action dims of (pi(s||g) / a_max)^2, from the actor module itself."""
    action = actor(td.select(*actor.in_keys).clone())["action"]
    return (action / high).pow(2).mean()


@pytest.mark.parametrize("loss_cls", [GoalConditionedTD3Loss, RGCACLoss])
def test_td3_and_rgcac_actor_losses_add_exactly_the_penalty(env, loss_cls):
    spec = env.full_action_spec["action"]
    td = batch(env, 3)
    losses = {}
    for weight in (0.0, 0.5):
        actor, critic = agent(env)
        loss = loss_cls(actor, critic, action_spec=spec, num_qvalue_nets=2, action_l2=weight)
        loss.make_value_estimator(gamma=0.98)
        losses[weight] = loss.actor_loss(td.clone())[0]
        if weight:
            penalty = expected_penalty(actor, td, spec.space.high)
            assert penalty > 0.01      # the actions are not all zero: the check can fail
            losses[weight].backward()  # and the gradient reaches the actor
            grad = loss.actor_network_params["module", "mlp", "0", "weight"].grad
            assert grad is not None and grad.abs().sum() > 0
    torch.testing.assert_close(losses[0.5] - losses[0.0], 0.5 * penalty.detach(),
                               rtol=1e-5, atol=1e-6)


def test_ddpg_loss_with_the_penalty_is_ddpgloss_plus_the_term(env):
    spec = env.full_action_spec["action"]
    td = batch(env, 4)
    actor, critic = agent(env)
    ref = DDPGLoss(actor, critic, delay_actor=True, delay_value=True, loss_function="l2")
    zero = PenalisedDDPGLoss(actor, critic, delay_actor=True, delay_value=True,
                             loss_function="l2", max_action=spec.space.high)
    half = PenalisedDDPGLoss(actor, critic, delay_actor=True, delay_value=True,
                             loss_function="l2", max_action=spec.space.high, action_l2=0.5)
    for loss in (ref, zero, half):
        loss.make_value_estimator(gamma=0.98)
    base = ref.loss_actor(td.clone())[0]
    torch.testing.assert_close(zero.loss_actor(td.clone())[0], base)
    penalty = expected_penalty(actor, td, spec.space.high).detach()
    assert penalty > 0.01
    torch.testing.assert_close(half.loss_actor(td.clone())[0], base + 0.5 * penalty,
                               rtol=1e-5, atol=1e-6)
    # the state_dict is DDPGLoss's: RDDPG checkpoints of either class load into the other
    assert set(half.state_dict()) == set(ref.state_dict())
    with pytest.raises(ValueError, match="max_action"):
        PenalisedDDPGLoss(actor, critic, max_action=0.0)


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), True, "1"])
def test_a_bad_weight_is_refused_by_name(env, bad):
    with pytest.raises(ValueError, match="action_l2"):
        check_action_l2(bad)
    actor, critic = agent(env)
    with pytest.raises(ValueError, match="action_l2"):
        GoalConditionedTD3Loss(actor, critic, action_spec=env.full_action_spec["action"],
                               action_l2=bad)


def test_config_default_is_the_papers_loss_and_old_runs_resume():
    cfg = validate(load_config(CFG, []))
    assert cfg.optim.action_l2 == 0.0                    # Table I: no penalty
    assert td3_loss_kwargs(validate(load_config(CFG, ["optim.action_l2=1.0"])),
                           make_env("Reach", seed=0))["action_l2"] == 1.0
    with pytest.raises(ConfigError, match=r"optim\.action_l2"):
        validate(load_config(CFG, ["optim.action_l2=-1.0"]))
    # a state.pt saved before the field existed resumes at 0, not at another value
    old = {"optim": {"gamma": 0.98}}
    assert config_differences(old, {"optim": {"gamma": 0.98, "action_l2": 0.0}}) == []
    assert config_differences(old, {"optim": {"gamma": 0.98, "action_l2": 1.0}}) == [
        "optim.action_l2: None -> 1.0"]


def test_sac_refuses_a_penalty_it_cannot_apply(tmp_path):
    with pytest.raises(ConfigError, match=r"optim\.action_l2=1\.0 is invalid for SAC-HER"):
        load_recipe("sac_her").main([*TINY, f"logger.out_dir={tmp_path}", "optim.action_l2=1.0"])
    assert not any(tmp_path.iterdir())                   # refused before any work


@pytest.mark.slow
def test_rddpg_recipe_trains_with_the_penalty(tmp_path):
    import json
    load_recipe("rddpg_her").main([*TINY, f"logger.out_dir={tmp_path}", "logger.backend=csv",
                                   "logger.exp_name=run", "optim.action_l2=1.0"])
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["config"]["optim"]["action_l2"] == 1.0
    assert summary["counters"]["optim_steps"] == 4 * 3
