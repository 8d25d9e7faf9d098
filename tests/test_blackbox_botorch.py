"""The black-box attack's botorch option (Algorithm 1 with a botorch model and acquisition):
the same UCB picks as the closed-form default, the same interface, inside the budget."""
from __future__ import annotations

import math

import gpytorch
import pytest
import torch
from botorch.acquisition import (LogExpectedImprovement, UpperConfidenceBound,
                                 qLogExpectedImprovement)
from botorch.models import SingleTaskGP
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn

from rgcrl_trl.attacks import BlackBoxAttack, make_attack
from rgcrl_trl.attacks.config import attack_from_config, make_mixed_attack
from rgcrl_trl.attacks.surrogate import BotorchSurrogate, _MaternGP, _standardise
from rgcrl_trl.config import ConfigError, validate_attack

torch.set_num_threads(1)


def _policy(obs_dim=6, goal_dim=3, act_dim=2, seed=0):
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        net = nn.Sequential(nn.Linear(obs_dim + goal_dim, 16), nn.Tanh(),
                            nn.Linear(16, act_dim), nn.Tanh())
        with torch.no_grad():
            net[0].weight.mul_(3.0)

    class Actor(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = net

        def forward(self, obs, goal):
            return self.net(torch.cat([obs, goal], -1))

    return TensorDictModule(Actor(), ["observation", "desired_goal"], ["action"])


def _states(lead=(8,), obs_dim=6, goal_dim=3, seed=5):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"observation": torch.randn(*lead, obs_dim, generator=g),
                       "desired_goal": torch.randn(*lead, goal_dim, generator=g)}, lead)


def _reference_ucb(x, y, xc, lengthscale, noise, beta):
    """botorch's UpperConfidenceBound on a SingleTaskGP built here, independently of the
    attack: zero mean, ScaleKernel(MaternKernel(2.5)), the same fixed lengthscale, outputscale
    1 and noise variance, no outcome transform. ``(N, C)``."""
    batch = torch.Size([x.shape[0]])
    covar = gpytorch.kernels.ScaleKernel(
        gpytorch.kernels.MaternKernel(nu=2.5, batch_shape=batch), batch_shape=batch)
    lik = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch)
    model = SingleTaskGP(x, y.unsqueeze(-1), likelihood=lik, covar_module=covar,
                         mean_module=gpytorch.means.ZeroMean(batch_shape=batch),
                         outcome_transform=None).to(x)
    covar.base_kernel.lengthscale = lengthscale
    covar.outputscale = 1.0
    lik.noise = noise
    model.eval()
    ucb = UpperConfidenceBound(model, beta=beta)    # mu + sqrt(beta) sigma
    with torch.no_grad():
        return ucb(xc.expand(x.shape[0], *xc.shape).transpose(0, 1).unsqueeze(-2)).T


@pytest.mark.parametrize("beta", [2.0, 0.5])
def test_default_ucb_picks_what_botorch_ucb_picks_on_the_same_data(beta):
    """Same probes, same standardised values, same candidates: the closed-form surrogate's UCB
    line (Alg. 1, line 2) and botorch's UpperConfidenceBound(beta) on an equivalent
    SingleTaskGP give the same values and pick the same candidate for every state. Both
    read ``beta`` as ``mu + sqrt(beta) sigma``, so the config's ``ucb_beta`` is botorch's
    ``beta`` unchanged."""
    g = torch.Generator().manual_seed(0)
    n, i, c, d1, d2 = 6, 7, 40, 3, 4
    x = [torch.rand(n, i, d1, generator=g, dtype=torch.float64) * 2 - 1,
         torch.rand(n, i, d2, generator=g, dtype=torch.float64) * 2 - 1]
    y = _standardise(torch.randn(n, i, generator=g, dtype=torch.float64))
    xc = [torch.rand(c, d1, generator=g, dtype=torch.float64) * 2 - 1,
          torch.rand(c, d2, generator=g, dtype=torch.float64) * 2 - 1]
    lengthscale, noise = 0.8, 1e-3
    attack = BlackBoxAttack(_policy(), beta=beta, noise=noise)
    ours_gp = attack.make_surrogate(n, lengthscale, None)
    assert isinstance(ours_gp, _MaternGP)
    ours_gp.condition(x, y)
    ours = attack._acquire(ours_gp, xc)                                   # (N, C)
    ref = _reference_ucb(torch.cat(x, -1), y, torch.cat(xc, -1), lengthscale, noise, beta)
    torch.testing.assert_close(ours, ref, atol=1e-6, rtol=1e-6)
    assert torch.equal(ours.argmax(-1), ref.argmax(-1))
    # beta read as a plain weight (mu + beta sigma) would give other values
    assert not torch.allclose(ours, _reference_ucb(torch.cat(x, -1), y, torch.cat(xc, -1),
                                                   lengthscale, noise, beta ** 2))

    # the attack's botorch surrogate: same picks, and a candidate equal to a probe skipped
    bot = BlackBoxAttack(_policy(), beta=beta, noise=noise, surrogate="botorch")
    bot_gp = bot.make_surrogate(n, lengthscale, None)
    assert isinstance(bot_gp, BotorchSurrogate)
    bot_gp.condition(x, y)
    theirs = bot._acquire(bot_gp, xc)
    torch.testing.assert_close(theirs, ref, atol=1e-6, rtol=1e-6)
    probe = [b[:, 2] for b in x]                                          # state k's 3rd probe
    with_probe = [torch.cat([b.unsqueeze(1), bc.expand(n, *bc.shape)], 1)
                  for b, bc in zip(probe, xc)]                            # (N, 1 + C, d)
    for acq in (attack._acquire(ours_gp, with_probe), bot._acquire(bot_gp, with_probe)):
        assert (acq[:, 0] == -1e9).all()
        assert torch.equal(acq[:, 1:].argmax(-1), ref.argmax(-1))
    mean, var = bot_gp.posterior(xc)
    mean0, var0 = ours_gp.posterior(xc)
    torch.testing.assert_close(mean, mean0, atol=1e-6, rtol=1e-6)
    torch.testing.assert_close(var, var0, atol=1e-6, rtol=1e-6)


def test_botorch_attack_makes_the_default_picks_through_the_same_interface():
    actor = _policy()
    td = _states((16,))
    ref = BlackBoxAttack(actor, 0.2, 0.1, seed=3)
    bot = BlackBoxAttack(actor, 0.2, 0.1, seed=3, surrogate="botorch")
    with torch.no_grad():
        c0 = bot.n_policy_calls
        out_ref, out_bot = ref.perturb(td), bot.perturb(td)
        assert bot.n_policy_calls - c0 == ref.iterations + 1   # I probes + pi(s||g), batched
    assert set(out_bot.keys()) == set(out_ref.keys()) == {"observation"}
    assert torch.equal(bot.last_delta, ref.last_delta)
    assert torch.equal(out_bot["observation"], out_ref["observation"])
    assert torch.equal(bot.last_history, ref.last_history)
    # the loss-side face writes the perturbed copy and keeps the clean observation
    written = bot(td.clone())
    assert torch.equal(written["observation"], td["observation"])
    assert "observation_perturbed" in written.keys()


@pytest.mark.parametrize("acquisition", ["ucb", "qlogei", "logei"])
@pytest.mark.parametrize("lead", [(), (5,), (2, 3)])
def test_botorch_attack_stays_in_the_budget(acquisition, lead):
    """``s~ = Delta^m s + Delta^a`` with ``||Delta^m - 1||_1 <= delta_m`` and
    ``||Delta^a||_1 <= delta_a`` (Eq. 5), for any leading shape and acquisition."""
    acq = {"ucb": None,                       # the shapes of best_f that docs/attacks.md gives
           "qlogei": lambda model, y: qLogExpectedImprovement(model, best_f=y.max(-1).values),
           "logei": lambda model, y: LogExpectedImprovement(
               model, best_f=y.max(-1, keepdim=True).values)}[acquisition]
    dm, da = 0.3, 0.05
    attack = make_attack("blackbox", _policy(), seed=1, delta_m=dm, delta_a=da,
                         iterations=5, surrogate="botorch", acquisition=acq)
    td = _states(lead)
    with torch.no_grad():
        f = attack.divergence(td)
    delta = attack.last_delta                                       # Delta - Delta_bar
    assert delta.shape == (*lead, 12)
    m, a = delta[..., :6], delta[..., 6:]
    assert (m.abs().sum(-1) <= dm * (1 + 1e-6)).all() and (a.abs().sum(-1) <= da * (1 + 1e-6)).all()
    assert (m.abs().sum(-1) > 0.5 * dm).all()                       # a real perturbation
    torch.testing.assert_close(attack.last_f.reshape(lead), f)      # the best probe it found
    assert f.shape == lead and (f > 0).all()


def test_botorch_perturbed_observation_is_delta_applied():
    attack = BlackBoxAttack(_policy(), 0.3, 0.05, seed=2, iterations=4, surrogate="botorch")
    td = _states((4,))
    with torch.no_grad():
        s_tilde = attack.perturb(td)["observation"]
    m, a = attack.last_delta[..., :6], attack.last_delta[..., 6:]
    torch.testing.assert_close(s_tilde, (1 + m) * td["observation"] + a)


def test_surrogate_option_errors_name_the_bad_value():
    actor = _policy()
    with pytest.raises(ValueError, match="'gpytorch'.*closed_form.*botorch"):
        BlackBoxAttack(actor, surrogate="gpytorch")
    with pytest.raises(ValueError, match="needs surrogate='botorch'"):
        BlackBoxAttack(actor, acquisition=lambda model, y: None)
    with pytest.raises(ValueError, match="fit_steps=3"):
        BlackBoxAttack(actor, surrogate="botorch", fit_steps=3)
    with pytest.raises(ValueError, match="callable"):
        BlackBoxAttack(actor, surrogate="botorch", acquisition="UCB")
    from omegaconf import OmegaConf
    from rgcrl_trl.config import load_config
    section = load_config("recipes/config_td3_her.yaml", []).attack
    assert section.blackbox_surrogate == "closed_form"
    bad = OmegaConf.merge(section, {"blackbox_surrogate": "bo_torch"})
    with pytest.raises(ConfigError, match="attack.blackbox_surrogate='bo_torch'"):
        validate_attack(bad)


def test_config_section_selects_the_surrogate():
    from omegaconf import OmegaConf
    from rgcrl_trl.config import load_config
    section = OmegaConf.to_container(load_config("recipes/config_td3_her.yaml", []).attack)
    actor = _policy()
    assert attack_from_config("blackbox", actor, section).surrogate == "closed_form"
    old = {k: v for k, v in section.items() if k != "blackbox_surrogate"}   # saved before it
    assert make_mixed_attack(old, actor, seed=0).blackbox.surrogate == "closed_form"
    section["blackbox_surrogate"] = "botorch"
    assert attack_from_config("blackbox", actor, section).surrogate == "botorch"
    mixed = make_mixed_attack(section, actor, seed=0)
    assert mixed.blackbox.surrogate == "botorch" and mixed.blackbox.beta == section["ucb_beta"]
    assert math.isclose(mixed.blackbox.make_surrogate(2, 1.0, None).beta, section["ucb_beta"])
