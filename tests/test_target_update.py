"""PolyakUpdate: TorchRL's SoftUpdate with a one-pass step; the same targets, the same state."""
import pytest
import torch
from torchrl.objectives import SACLoss, SoftUpdate

from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic
from rgcrl_trl.objectives.target_update import PolyakUpdate
from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss


def td3_loss(seed):
    env = make_env("Reach", seed=0)
    torch.manual_seed(seed)
    actor, critic, _ = make_actor_critic(env)
    return GoalConditionedTD3Loss(actor, critic, loss_function="l2",
                                  action_spec=env.full_action_spec["action"], num_qvalue_nets=2,
                                  policy_noise=0.2, noise_clip=0.5)


def move_sources(loss, seed):
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in loss.parameters():
            p.add_(torch.randn(p.shape, generator=g) * 0.1)


def targets(loss):
    return {n: b.clone() for n, b in loss.named_buffers() if n.startswith("target_")}


def test_polyak_update_equals_soft_update_and_keeps_its_state():
    """Two copies of a TD3 loss, one updated by SoftUpdate and one by PolyakUpdate, with the
    sources moved between steps: every target equal after each step (actor and twin critic,
    not only one of them), the state_dict interchangeable, a loaded loss still updated."""
    ref, new = td3_loss(0), td3_loss(0)
    su, pu = SoftUpdate(ref, tau=0.05), PolyakUpdate(new, tau=0.05)
    before = targets(new)
    for step in range(4):
        move_sources(ref, step), move_sources(new, step)
        su.step(), pu.step()
        a, b = targets(ref), targets(new)
        assert a.keys() == b.keys()
        for k in a:
            torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-7)
    moved = {k for k in before if not torch.equal(before[k], b[k])}
    assert any(k.startswith("target_actor") for k in moved)
    assert any(k.startswith("target_qvalue") for k in moved)
    assert pu.state_dict() == su.state_dict()
    pu.load_state_dict(su.state_dict())
    # a checkpoint loaded into the loss (in place) is what the next step reads
    other = td3_loss(1)
    new.load_state_dict(other.state_dict())
    ref.load_state_dict(other.state_dict())
    su.step(), pu.step()
    a, b = targets(ref), targets(new)
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-7)


def sac_loss(seed):
    from rgcrl_trl.models import make_sac_actor
    env = make_env("Reach", seed=0)
    torch.manual_seed(seed)
    _, critic, normalizer = make_actor_critic(env)
    actor = make_sac_actor(env, normalizer)
    return SACLoss(actor, critic, num_qvalue_nets=2, action_spec=env.full_action_spec["action"])


def test_polyak_update_on_sac_updates_the_critics_targets_as_soft_update_does():
    """SAC has target critics only: the same pairs as SoftUpdate's, all of them moved."""
    ref, new = sac_loss(0), sac_loss(0)
    su, pu = SoftUpdate(ref, tau=0.1), PolyakUpdate(new, tau=0.1)
    before = targets(new)
    assert before and all(k.startswith("target_qvalue") for k in before)
    move_sources(ref, 3), move_sources(new, 3)
    su.step(), pu.step()
    a, b = targets(ref), targets(new)
    for k in a:
        torch.testing.assert_close(b[k], a[k], rtol=0, atol=1e-7)
    assert all(not torch.equal(before[k], b[k]) for k in b if "mlp" in k)


def test_polyak_update_refuses_bad_arguments():
    with pytest.raises(ValueError, match="tau or eps"):
        PolyakUpdate(td3_loss(0), tau=0.1, eps=0.9)
    with pytest.raises(ValueError):
        PolyakUpdate(torch.nn.Linear(2, 2), tau=0.1)
