"""Baselines' own pieces: the SAC actor and its loss wiring, RDDPG's adversarial batches."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Composite, Unbounded
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import DDPGLoss, SACLoss

from rgcrl_trl.attacks import PolicyDivergence, make_attack
from rgcrl_trl.config import ConfigError, load_config
from rgcrl_trl.models import make_actor_critic, make_sac_actor
from rgcrl_trl.objectives.rddpg import AdversarialObservations
from test_recipes import load_recipe

ROOT = Path(__file__).resolve().parents[1]
OBS, GOAL = 5, 3
LOW, HIGH = torch.tensor([-2.0, 0.0, -1.0]), torch.tensor([3.0, 1.0, 1.0])


class _SpecEnv:
    """Just the specs the model factories read (an asymmetric action box)."""
    observation_spec = Composite(observation=Unbounded(shape=(OBS,)),
                                 desired_goal=Unbounded(shape=(GOAL,)))
    full_action_spec = Composite(action=Bounded(low=LOW, high=HIGH, shape=(3,)))


def batch(n=64, scale=1.0, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs, goal = torch.randn(n, OBS, generator=g) * scale, torch.randn(n, GOAL, generator=g)
    return TensorDict({
        "observation": obs, "desired_goal": goal,
        "action": LOW + (HIGH - LOW) * torch.rand(n, 3, generator=g),
        "next": {"observation": obs + 0.1, "desired_goal": goal,
                 "reward": -torch.rand(n, 1, generator=g),
                 "done": torch.zeros(n, 1, dtype=torch.bool),
                 "terminated": torch.zeros(n, 1, dtype=torch.bool)},
    }, [n])


# --------------------------------------------------------------------------- SAC actor
@pytest.fixture()
def sac():
    _, critic, normalizer = make_actor_critic(_SpecEnv())
    return make_sac_actor(_SpecEnv(), normalizer), critic, normalizer


def test_sac_deterministic_action_is_tanh_of_mean_inside_the_box(sac):
    actor, _, _ = sac
    td = batch(scale=1e4)  # saturating inputs
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        out = actor(td.clone())
        again = actor(td.clone())["action"]
    a = out["action"]
    expected = LOW + (HIGH - LOW) * (torch.tanh(out["loc"]) + 1) / 2
    torch.testing.assert_close(a, expected)
    torch.testing.assert_close(a, again, rtol=0, atol=0)
    assert ((a >= LOW) & (a <= HIGH)).all() and torch.isfinite(a).all()
    # the attacks' objective sees the same deterministic action (Eq. 4 is 0 without change)
    f = PolicyDivergence(actor)
    torch.testing.assert_close(f.action(td), a.detach())
    assert f(td, {"observation": td["observation"]}).abs().max() == 0


def test_sac_random_mode_samples_inside_the_box(sac):
    actor, _, _ = sac
    td = batch(256)
    with set_exploration_type(ExplorationType.RANDOM):
        a, b = actor(td.clone())["action"], actor(td.clone())["action"]
    assert not torch.equal(a, b)
    assert ((a >= LOW) & (a <= HIGH)).all()


def test_sac_actor_reads_the_shared_normalizer(sac):
    actor, _, normalizer = sac
    td = batch()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        before = actor(td.clone())["action"]
        normalizer.update(batch(500, scale=10.0, seed=1))
        after = actor(td.clone())["action"]
    assert not torch.allclose(before, after)
    assert not any("normalizer" in k or "obs." in k for k in actor.state_dict())


@pytest.mark.parametrize("algo", ["sac", "ddpg"])
def test_loss_terms_touch_disjoint_parameters(sac, algo):
    """SummedLossStepper's premise: the sum's gradient is each term's on its own parameters."""
    actor, critic, _ = sac
    if algo == "sac":
        loss = SACLoss(actor, critic, num_qvalue_nets=2, loss_function="l2",
                       action_spec=_SpecEnv.full_action_spec["action"])
        assert loss.target_entropy == -3.0
        groups = {"loss_actor": loss.actor_network_params,
                  "loss_qvalue": loss.qvalue_network_params, "loss_alpha": loss.log_alpha}
    else:
        actor, critic, _ = make_actor_critic(_SpecEnv())
        loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
        groups = {"loss_actor": loss.actor_network_params,
                  "loss_value": loss.value_network_params}
    loss.make_value_estimator(gamma=0.98)
    td = batch()
    out = loss(td.clone())
    for term, own in groups.items():
        loss.zero_grad(set_to_none=True)
        torch.manual_seed(0)
        out[term].backward(retain_graph=True)
        for name, params in groups.items():
            tensors = [params] if isinstance(params, torch.Tensor) else \
                [p for p in params.values(True, True) if p.requires_grad]
            touched = any(p.grad is not None and p.grad.abs().sum() > 0 for p in tensors)
            assert touched == (name == term), (term, name)


# --------------------------------------------------------------------------- RDDPG
@pytest.fixture()
def rddpg():
    torch.manual_seed(0)
    actor, critic, normalizer = make_actor_critic(_SpecEnv())
    normalizer.update(batch(500, seed=2))
    loss = DDPGLoss(actor, critic, delay_actor=True, delay_value=True)
    attack = make_attack("critic", actor, critic=critic, seed=0, delta_m=0.05, delta_a=0.05,
                         steps=3)
    return actor, critic, loss, attack


@pytest.mark.parametrize("adv_prob, n, k", [(0.5, 64, 32), (0.3, 50, 15), (0.0, 8, 0),
                                            (1.0, 8, 8)])
def test_adversarial_batch_perturbs_the_share_inside_the_budget(rddpg, adv_prob, n, k):
    actor, critic, _, attack = rddpg
    params = [*actor.parameters(), *critic.parameters()]
    before = [p.detach().clone() for p in params]
    op = AdversarialObservations(attack, adv_prob, seed=0)
    td = batch(n)
    out = op(td.clone())
    idx = op.last_index
    assert idx.numel() == k and idx.unique().numel() == k
    rest = torch.ones(n, dtype=torch.bool)
    rest[idx] = False
    obs, obs_t = td["observation"], out["observation"]
    assert torch.equal(obs_t[rest], obs[rest])                       # others untouched
    assert (obs_t[idx] != obs[idx]).any(-1).all()                    # every chosen one moved
    assert (out.exclude("observation") == td.exclude("observation")).all()  # incl. next obs
    assert not obs_t.requires_grad
    if k:
        P, dims = attack.perturbation, (OBS,)
        assert P.is_feasible(attack.last_delta, dims).all()          # inside the L1 budget
        torch.testing.assert_close(obs_t[idx],
                                   P.apply({"observation": obs[idx]}, attack.last_delta,
                                           dims)["observation"])
    for p, b in zip(params, before):                                  # no gradient leak
        assert p.grad is None and torch.equal(p, b)


def test_adversarial_batch_lowers_q_and_repeats_with_its_seed(rddpg):
    actor, critic, _, attack = rddpg
    td = batch(128)
    a = AdversarialObservations(attack, 0.5, seed=3)(td.clone())
    b = AdversarialObservations(attack, 0.5, seed=3)(td.clone())
    assert torch.equal(a["observation"], b["observation"])

    def q_of_action_from(obs):
        with torch.no_grad():
            act = actor(td.clone().set("observation", obs))["action"]
            return critic(td.clone().set("action", act))["state_action_value"]

    assert q_of_action_from(a["observation"]).mean() < q_of_action_from(td["observation"]).mean()


def test_attack_reads_the_current_ddpg_critic(rddpg):
    """The attack holds the modules given to DDPGLoss, which share the loss's parameters: after
    a change of the loss's critic it perturbs as an attack built on the changed critic does,
    not as one built on the critic before the change."""
    import copy

    actor, critic, loss, attack = rddpg
    td = batch(16)
    before = copy.deepcopy(critic)
    with torch.no_grad():                 # flip the sign of Q: the attack must turn around
        loss.value_network_params["module", "mlp", "4", "weight"].neg_()
        loss.value_network_params["module", "mlp", "4", "bias"].neg_()
    got = attack.perturb(td)["observation"]

    def built_on(net):
        return make_attack("critic", actor, critic=net, seed=0, delta_m=0.05, delta_a=0.05,
                           steps=3).perturb(td)["observation"]
    torch.testing.assert_close(got, built_on(copy.deepcopy(critic)))
    assert (got - built_on(before)).abs().max() > 1e-3
    assert "target_actor_network_params" in dict(loss.named_children())


def test_adv_prob_out_of_range_is_refused(rddpg):
    with pytest.raises(ValueError, match="adv_prob"):
        AdversarialObservations(rddpg[3], 1.5)


# --------------------------------------------------------------------------- configs
@pytest.mark.parametrize("recipe, override, field", [
    ("sac_her", "sac.lr_alpha=0", "sac.lr_alpha"),
    ("sac_her", "sac.alpha_init=100", "sac.alpha_init"),
    ("sac_her", "sac.target_entropy=high", "sac.target_entropy"),
    ("rddpg_her", "rddpg.adv_prob=1.5", "rddpg.adv_prob"),
    ("rddpg_her", "rddpg.attack_steps=0", "rddpg.attack_steps"),
])
def test_baseline_configs_refuse_bad_values(recipe, override, field):
    module = load_recipe(recipe)
    validate = module.validate_sac if recipe == "sac_her" else module.validate_rddpg
    validate(load_config(module.CONFIG, []))  # the defaults are valid
    with pytest.raises(ConfigError, match=field):
        validate(load_config(module.CONFIG, [override]))
