"""inf or nan given to the projection, an attack or a loss is refused with a ValueError that
names the entry, instead of coming out as NaN (``project_l1_ball([inf, 1])`` was
``[nan, 0]``)."""
import re

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from rgcrl_trl.attacks import ATTACKS, make_attack, project_l1_ball
from rgcrl_trl.attacks.transform import ObservationAttack
from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
from test_equations import hand_batch, make_loss

BAD = [float("inf"), float("-inf"), float("nan")]


@pytest.mark.parametrize("bad", BAD)
def test_projection_refuses_a_non_finite_point(bad):
    with pytest.raises(ValueError, match="non-finite"):
        project_l1_ball(torch.tensor([bad, 1.0]), 0.5)
    with pytest.raises(ValueError, match="non-finite"):
        project_l1_ball(torch.tensor([[0.1, 0.2], [bad, 0.0]]), torch.tensor([1.0, 1.0]))
    with pytest.raises(ValueError, match="radius"):
        project_l1_ball(torch.tensor([2.0, 1.0]), bad)
    # a finite point, however large, is projected (no overflow is taken for an inf)
    torch.testing.assert_close(project_l1_ball(torch.tensor([3e38, 0.0]), 0.5),
                               torch.tensor([0.5, 0.0]))


def _policy():
    W = torch.randn(2, 6, generator=torch.Generator().manual_seed(0))
    return TensorDictModule(lambda s, g: torch.tanh(torch.cat([s, g], -1) @ W.T),
                            in_keys=["observation", "desired_goal"], out_keys=["action"])


def _critic():
    return TensorDictModule(lambda s, g, a: (s.sum(-1, keepdim=True) + a.sum(-1, keepdim=True)),
                            in_keys=["observation", "desired_goal", "action"],
                            out_keys=["state_action_value"])


@pytest.mark.parametrize("name", sorted(ATTACKS))
@pytest.mark.parametrize("key", ["observation", "desired_goal"])
def test_every_attack_names_the_non_finite_entry(name, key):
    kw = {"std": torch.ones(4)} if name == "pgd" else {}
    attack = make_attack(name, _policy(), critic=_critic(), seed=0, **kw)
    td = TensorDict(observation=torch.randn(5, 4), desired_goal=torch.randn(5, 2),
                    batch_size=[5])
    attack(td.clone())                                  # finite input: attacked
    td[key][3, 1] = float("nan")
    with pytest.raises(ValueError, match=f"'{key}' holds non-finite"):
        attack(td.clone())
    with pytest.raises(ValueError, match=f"'{key}' holds non-finite"):
        ObservationAttack(attack).forward(td.clone())   # the env face: the same check


@pytest.mark.parametrize("key", [("next", "reward"), ("next", "observation"), "action",
                                 "observation", "desired_goal", ("next", "desired_goal")])
def test_critic_loss_names_the_non_finite_entry(key):
    loss, _ = make_loss()
    td = hand_batch()
    td[key].view(-1)[0] = float("inf")
    with pytest.raises(ValueError, match=re.escape(
            f"RGCACLoss.value_loss: the entry {key!r} holds non-finite")):
        loss.value_loss(td)
    with pytest.raises(ValueError, match="holds non-finite"):
        loss(td)


@pytest.mark.parametrize("key", ["observation", "observation_perturbed", "desired_goal"])
def test_actor_and_dual_losses_name_the_non_finite_entry(key):
    loss, _ = make_loss()
    td = hand_batch()
    td[key][2, 0] = float("nan")
    with pytest.raises(ValueError, match=f"^RGCACLoss: the entry {key!r} holds non-finite"):
        loss.actor_loss(td)
    with pytest.raises(ValueError, match=f"{key!r} holds non-finite"):
        loss.lambda_loss(td)
    if key != "observation_perturbed":                  # TD3 does not read s~
        td3, _ = make_loss(GoalConditionedTD3Loss)
        with pytest.raises(ValueError, match=f"^GoalConditionedTD3Loss.actor_loss: the entry "
                                             f"{key!r} holds non-finite"):
            td3.actor_loss(td)
