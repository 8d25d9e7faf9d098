"""Clipped critic targets (``optim.clip_target``): y = clamp(r + gamma (1 - d) V', low, high),
for the project's TD3-family losses and for TorchRL's SACLoss, with the expected numbers
worked out by hand (tests/test_equations.py's networks and batch)."""
import math
import sys
from pathlib import Path

import pytest
import torch
from torchrl.objectives import SACLoss
from torchrl.objectives.value import TD0Estimator

from rgcrl_trl.config import ConfigError, load_config
from rgcrl_trl.objectives.bounded_target import (BoundedTD0Estimator, bound_value_targets,
                                                  sparse_return_bounds)
from rgcrl_trl.objectives.rgcac import RGCACLoss
from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
from rgcrl_trl.pipeline import make_value_estimator

from test_equations import (GAMMA, HIGH, LOW, NOISE_CLIP, POLICY_NOISE, B, _SpecEnv, hand_batch,
                            make_loss, pi, q)

RECIPES = Path(__file__).resolve().parents[1] / "recipes"


def test_sparse_return_bounds():
    assert sparse_return_bounds(0.95) == pytest.approx((-20.0, 0.0))
    assert sparse_return_bounds(0.98) == pytest.approx((-50.0, 0.0))
    assert sparse_return_bounds(1.0) == (-math.inf, 0.0)
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match=f"gamma={bad}"):
            sparse_return_bounds(bad)


def test_bounds_must_be_ordered():
    with pytest.raises(ValueError, match="low=0.0, high=-1.0"):
        BoundedTD0Estimator(low=0.0, high=-1.0, gamma=0.9, value_network=None)


@pytest.mark.parametrize("cls", [GoalConditionedTD3Loss, RGCACLoss])
def test_td3_family_target_is_the_clamped_eq15_target(cls):
    """y = clamp(r + gamma (1 - d) min_z Q'_z(s', a'), -1/(1-gamma), 0), the rest of Eq. 14-17
    unchanged; the target critics are shifted so that targets fall on both sides."""
    loss, norm = make_loss(cls)
    with torch.no_grad():     # the targets' output bias: Q' around +-15 (bounds: -10, 0)
        last = max(k for k in loss.target_qvalue_network_params.keys(True, True)
                   if k[:2] == ("module", "mlp") and k[-1] == "bias")
        loss.target_qvalue_network_params[last].copy_(torch.tensor([[15.0], [15.0]]))
    td = hand_batch()
    bound_value_targets(loss, *sparse_return_bounds(GAMMA))
    low, high = sparse_return_bounds(GAMMA)
    torch.manual_seed(11)
    nu = torch.randn(B, 2)
    torch.manual_seed(11)
    got, meta = loss.value_loss(td.clone())
    with torch.no_grad():
        eps = (POLICY_NOISE * nu).clamp(-NOISE_CLIP, NOISE_CLIP)
        s1, g1 = td["next", "observation"], td["next", "desired_goal"]
        a1 = torch.maximum(torch.minimum(pi(loss.target_actor_network_params, norm, s1, g1) + eps,
                                         HIGH), LOW)
        tq = torch.minimum(*[q(loss.target_qvalue_network_params, z, norm, s1, g1, a1)
                             for z in (0, 1)])
        not_done = 1.0 - td["next", "terminated"].squeeze(-1).float()
        y_raw = td["next", "reward"].squeeze(-1) + GAMMA * not_done * tq
        y = y_raw.clamp(low, high)
        cur = [q(loss.qvalue_network_params, z, norm, td["observation"], td["desired_goal"],
                 td["action"]) for z in (0, 1)]
    assert (y_raw > high).any() and (y_raw < high).any()   # both clamped and kept samples
    torch.testing.assert_close(meta["target_value"], y, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got, ((cur[0] - y) ** 2 + (cur[1] - y) ** 2).mean(),
                               rtol=1e-5, atol=1e-6)
    # and below the lower bound
    with torch.no_grad():
        loss.target_qvalue_network_params[last].copy_(torch.tensor([[-40.0], [-40.0]]))
    _, meta = loss.value_loss(td.clone())
    r = td["next", "reward"].squeeze(-1)
    assert (meta["target_value"][not_done.bool()] == low).all()
    torch.testing.assert_close(meta["target_value"][~not_done.bool()], r[~not_done.bool()])


def _sac_loss():
    """SACLoss on the project's critic (one hidden layer of 8) and SAC actor; the target
    critics give +50 everywhere."""
    from rgcrl_trl.models import make_actor_critic, make_sac_actor
    torch.manual_seed(0)
    _, critic, normalizer = make_actor_critic(_SpecEnv(), hidden=(8,))
    actor = make_sac_actor(_SpecEnv(), normalizer, hidden=(8,))
    loss = SACLoss(actor, critic, num_qvalue_nets=2, loss_function="l2",
                   action_spec=_SpecEnv.full_action_spec["action"])
    loss.make_value_estimator(gamma=GAMMA)
    with torch.no_grad():
        for k, p in loss.target_qvalue_network_params.items(True, True):
            if k[:2] == ("module", "mlp"):
                p.zero_()
        last = max(k for k in loss.target_qvalue_network_params.keys(True, True)
                   if k[:2] == ("module", "mlp") and k[-1] == "bias")
        loss.target_qvalue_network_params[last].fill_(50.0)
    return loss, normalizer


def test_sac_target_is_clamped_through_its_value_estimator():
    """SACLoss takes its target from ``value_estimator.value_estimate``. With the target
    critics at +50, r + gamma (min Q' - alpha log pi) is far above 0 for every sample, so
    the clipped target is exactly 0 and the critic loss is sum_z mean_b Q_z(s, a, g)^2."""
    loss, norm = _sac_loss()
    td = hand_batch()
    td["next", "terminated"][:] = False
    td["next", "done"][:] = False
    torch.manual_seed(3)
    plain = loss.qvalue_v2_loss(td.clone())[0]
    estimator = bound_value_targets(loss, *sparse_return_bounds(GAMMA))
    assert loss.value_estimator is estimator and estimator.gamma.item() == pytest.approx(GAMMA)
    torch.manual_seed(3)
    clipped = loss.qvalue_v2_loss(td.clone())[0]
    with torch.no_grad():
        cur = [q(loss.qvalue_network_params, z, norm, td["observation"], td["desired_goal"],
                 td["action"]) for z in (0, 1)]
    torch.testing.assert_close(clipped, (cur[0] ** 2 + cur[1] ** 2).mean(), rtol=1e-5, atol=1e-6)
    # unclipped, the targets are around 0.9 * 50: a different loss
    assert not torch.isclose(plain, clipped, rtol=1e-2)


def test_only_td0_is_bounded():
    loss, _ = make_loss(GoalConditionedTD3Loss)
    assert type(loss.value_estimator) is TD0Estimator
    bound_value_targets(loss, -1.0, 0.0)
    with pytest.raises(ValueError, match="BoundedTD0Estimator; clipped targets are defined"):
        bound_value_targets(loss, -1.0, 0.0)


def test_make_value_estimator_follows_the_config():
    for clip, kind in ((False, TD0Estimator), (True, BoundedTD0Estimator)):
        cfg = load_config(RECIPES / "config_td3_her.yaml",
                          ["optim.gamma=0.95", f"optim.clip_target={str(clip).lower()}"])
        loss, _ = make_loss(GoalConditionedTD3Loss)
        est = make_value_estimator(cfg, loss)
        assert type(est) is kind and est.gamma.item() == pytest.approx(0.95)
        if clip:
            assert (est.low, est.high) == pytest.approx((-20.0, 0.0))


def test_adversary_refuses_clipped_targets():
    sys.path.insert(0, str(RECIPES))
    import adversary
    victim = Path(__file__).resolve().parents[1] / "models" / "Reach" / "td3_her_s0.pt"
    cfg = load_config(RECIPES / "config_adversary.yaml",
                      [f"adversary.victim={victim}", "optim.clip_target=true"])
    with pytest.raises(ConfigError, match="optim.clip_target=true is invalid for an adversary"):
        adversary.validate_adversary(cfg)
