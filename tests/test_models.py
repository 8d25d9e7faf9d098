import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import TD3Loss

from rgcrl_trl.envs import make_env
from rgcrl_trl.models import (ExplorationNoise, RunningNorm, make_actor_critic,
                              make_exploration_policy)


@pytest.fixture(scope="module")
def pick():
    return make_env("PickAndPlace", seed=0)


def test_shapes_from_specs(pick):
    actor, critic, norm = make_actor_critic(pick)
    td = pick.reset()
    actor(td)
    assert td["action"].shape == (4,)
    assert critic(td)["state_action_value"].shape == (1,)
    assert actor.in_keys == ["observation", "desired_goal"]
    # Table I: 2 x 256 ReLU hidden layers
    widths = [m.out_features for m in actor.module.mlp if isinstance(m, torch.nn.Linear)]
    assert widths == [256, 256, 4]
    assert any(isinstance(m, torch.nn.ReLU) for m in critic.module.mlp)


def test_actions_bounded_for_extreme_inputs(pick):
    actor, _, _ = make_actor_critic(pick, normalize=False)
    td = TensorDict({"observation": torch.randn(64, 19) * 1e4,
                     "desired_goal": torch.randn(64, 3) * 1e4}, [64])
    a = actor(td)["action"]
    assert a.abs().max() <= 1.0 and torch.isfinite(a).all()


def test_running_norm_matches_data_and_is_order_independent():
    x = torch.randn(1000, 5, dtype=torch.float64) * torch.tensor([1.0, 2, 3, 4, 0.001]) + 3
    a, b = RunningNorm(5), RunningNorm(5)
    a.update(x)
    for chunk in x.split(37):
        b.update(chunk)
    torch.testing.assert_close(a.mean, x.mean(0))
    torch.testing.assert_close(b.mean, x.mean(0))
    std = x.std(0, unbiased=False).clamp_min(1e-2).float()
    torch.testing.assert_close(a.std, std)
    torch.testing.assert_close(b.std, std)
    y = a(x.float())
    assert y.abs().max() <= 5.0
    assert abs(y[:, 0].mean()) < 1e-4


def test_running_norm_rejects_nan():
    with pytest.raises(ValueError, match="non-finite"):
        RunningNorm(2).update(torch.tensor([[0.0, float("nan")]]))


def test_normalizer_shared_and_not_copied_into_targets(pick):
    actor, critic, norm = make_actor_critic(pick)
    loss = TD3Loss(actor, critic, action_spec=pick.full_action_spec["action"], num_qvalue_nets=2)
    keys = list(loss.state_dict().keys())
    assert not any("mean" in k or "m2" in k or "count" in k for k in keys)
    assert actor.module.normalizer is critic.module.normalizer is norm
    # an update changes what the actor and critic compute
    td = pick.reset()
    before = actor(td.clone())["action"]
    norm.obs.update(torch.randn(100, 19) * 10 + 5)
    assert not torch.allclose(before, actor(td.clone())["action"])


def test_exploration_noise_only_when_exploring(pick):
    actor, _, _ = make_actor_critic(pick)
    policy = make_exploration_policy(actor, pick, sigma=0.5, random_prob=0.5)
    td = pick.reset().expand(256).clone()
    clean = actor(td.clone())["action"]
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(policy(td.clone())["action"], clean)
    with set_exploration_type(ExplorationType.RANDOM):
        noisy = policy(td.clone())["action"]
    assert not torch.allclose(noisy, clean)
    assert noisy.abs().max() <= 1.0


def test_exploration_bad_args():
    with pytest.raises(ValueError, match="random_prob"):
        ExplorationNoise(-torch.ones(2), torch.ones(2), 0.1, 1.5)
