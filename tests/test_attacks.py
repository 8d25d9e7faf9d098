"""Tests of rgcrl_trl.attacks: budgets, projection, strength, gradients, seeding, faces."""
from __future__ import annotations

import math

import gpytorch
import pytest
import torch
from hypothesis import given, settings, strategies as st
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from rgcrl_trl.attacks import (
    ATTACKS, BlackBoxAttack, CriticAttack, MixedAttack, ObservationAttack, PerturbationSet,
    PGDAttack, PolicyDivergence, RandomAttack, WhiteBoxAttack, make_attack, project_l1_ball,
    sample_l1_ball)
from rgcrl_trl.attacks.blackbox import _BatchGP, _FittedGP, _MaternGP

torch.set_num_threads(1)
FAST = dict(steps=3)           # white-box / critic / pgd
FAST_BB = dict(iterations=4, n_candidates=16)


# --------------------------------------------------------------------------- helpers
class _Actor(nn.Module):
    def __init__(self, obs_dim, goal_dim, act_dim, hidden):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + goal_dim, hidden), nn.Tanh(),
                                 nn.Linear(hidden, act_dim), nn.Tanh())

    def forward(self, obs, goal):
        return self.net(torch.cat([obs, goal], -1))


class _Critic(nn.Module):
    def __init__(self, obs_dim, goal_dim, act_dim, hidden):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(obs_dim + goal_dim + act_dim, hidden), nn.Tanh(),
                                 nn.Linear(hidden, 1))

    def forward(self, obs, goal, action):
        return self.net(torch.cat([obs, goal, action], -1))


def small_policy(obs_dim=4, goal_dim=2, act_dim=2, hidden=16, seed=0, scale=3.0):
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        actor = _Actor(obs_dim, goal_dim, act_dim, hidden)
        with torch.no_grad():
            actor.net[0].weight.mul_(scale)  # sensitive enough for small budgets
        critic = _Critic(obs_dim, goal_dim, act_dim, hidden)
    return (TensorDictModule(actor, ["observation", "desired_goal"], ["action"]),
            TensorDictModule(critic, ["observation", "desired_goal", "action"],
                             ["state_action_value"]))


def batch_td(lead=(8,), obs_dim=4, goal_dim=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(observation=torch.randn(*lead, obs_dim, generator=g),
                      desired_goal=torch.randn(*lead, goal_dim, generator=g),
                      batch_size=list(lead))


def build(name, actor, critic, dm, da, seed=0, obs_dim=4):
    std = torch.linspace(0.5, 2.0, obs_dim)
    cfg = dict(delta_m=dm, delta_a=da)
    if name in ("whitebox", "critic"):
        cfg.update(FAST)
    if name == "blackbox":
        cfg.update(FAST_BB)
    if name == "mixed":
        cfg.update(whitebox=FAST, blackbox=FAST_BB, omega=0.5, draw="sample")
    if name == "pgd":
        cfg = dict(eps=dm, steps=3)
    return make_attack(name, actor, seed=seed, critic=critic, std=std, **cfg), std


def bound(r):
    return r * (1 + 1e-5) + 1e-6


@pytest.fixture(scope="module")
def reach():
    """A Reach env, a make_actor_critic policy with its normaliser fitted on a rollout."""
    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import make_actor_critic
    torch.manual_seed(0)
    env = make_env("Reach", seed=0)
    actor, critic, normalizer = make_actor_critic(env)
    with torch.no_grad():
        rollout = env.rollout(160, actor, break_when_any_done=False)
    normalizer.update(rollout)
    states = rollout[:128].select("observation", "desired_goal").clone()
    return env, actor, critic, normalizer, states


# --------------------------------------------------------------------------- projection
def test_projection_known_cases():
    x = torch.tensor([[3.0, 1.0], [0.5, -0.25], [-2.0, 2.0], [1.0, 1.0]])
    r = torch.tensor([2.0, 1.0, 1.0, 0.0])
    out = project_l1_ball(x, r)
    expected = torch.tensor([[2.0, 0.0], [0.5, -0.25], [-0.5, 0.5], [0.0, 0.0]])
    torch.testing.assert_close(out, expected)


def _bisection_projection(x: torch.Tensor, r: float) -> torch.Tensor:
    """Independent reference: theta solving sum(max(|x| - theta, 0)) = r by bisection."""
    x = x.double()
    if x.abs().sum() <= r:
        return x
    lo, hi = 0.0, float(x.abs().max())
    for _ in range(200):
        mid = (lo + hi) / 2
        if (x.abs() - mid).clamp_min(0).sum() > r:
            lo = mid
        else:
            hi = mid
    return x.sign() * (x.abs() - hi).clamp_min(0)


@settings(max_examples=20, deadline=None)
@given(d=st.integers(1, 12), n=st.integers(1, 6), r=st.floats(0, 3), seed=st.integers(0, 10**6),
       scale=st.floats(0.01, 10))
def test_projection_properties(d, n, r, seed, scale):
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g, dtype=torch.float64) * scale
    w = project_l1_ball(x, r)
    assert (w.abs().sum(-1) <= r * (1 + 1e-9) + 1e-12).all()                  # inside the ball
    torch.testing.assert_close(project_l1_ball(w, r), w)                      # idempotent
    for i in range(n):                                                        # = brute force
        torch.testing.assert_close(w[i], _bisection_projection(x[i], r), atol=1e-9, rtol=1e-9)
    # closest point: no feasible point is nearer to x
    y = sample_l1_ball((n, 64), d, r, generator=g, dtype=torch.float64)
    assert ((x.unsqueeze(1) - y).norm(dim=-1) >= (x - w).norm(dim=-1, keepdim=True) - 1e-9).all()


def test_projection_batched_radius_and_inside_unchanged():
    x = torch.randn(3, 4, 5)
    r = torch.rand(3, 4) * 3
    w = project_l1_ball(x, r)
    assert w.shape == x.shape
    inside = x.abs().sum(-1) <= r
    assert torch.equal(w[inside], x[inside])
    assert (w.abs().sum(-1) <= bound(r)).all()


def test_sample_l1_ball_inside_and_boundary():
    g = torch.Generator().manual_seed(0)
    x = sample_l1_ball((2000,), 6, 0.3, generator=g)
    assert (x.abs().sum(-1) <= bound(0.3)).all()
    # uniform in the ball: ||x||_1 / r ~ Beta(d, 1), mean d / (d + 1)
    assert abs(float(x.abs().sum(-1).mean() / 0.3) - 6 / 7) < 0.01
    b = sample_l1_ball((100,), 6, 0.3, generator=g, boundary=True)
    torch.testing.assert_close(b.abs().sum(-1), torch.full((100,), 0.3))


@pytest.mark.parametrize("bad", [-0.1, float("nan"), float("inf"), "x"])
def test_bad_budget_raises_naming_value(bad):
    with pytest.raises(ValueError, match="delta_m"):
        PerturbationSet(delta_m=bad, delta_a=0.1)
    with pytest.raises(ValueError, match="delta_a"):
        WhiteBoxAttack(small_policy()[0], delta_m=0.1, delta_a=bad)
    with pytest.raises(ValueError, match="eps"):
        PGDAttack(small_policy()[0], torch.ones(4), eps=bad)


# --------------------------------------------------------------------------- budgets
@pytest.mark.parametrize("name", sorted(ATTACKS))
@settings(max_examples=10, deadline=None)
@given(obs_dim=st.integers(1, 6),
       goal_dim=st.integers(1, 3), lead=st.lists(st.integers(1, 4), min_size=0, max_size=2),
       dm=st.sampled_from([0.0, 0.01, 0.3]), da=st.sampled_from([0.0, 0.02, 1.0]),
       seed=st.integers(0, 1000))
def test_every_attack_stays_in_budget(name, obs_dim, goal_dim, lead, dm, da, seed):
    actor, critic = small_policy(obs_dim, goal_dim, 2, hidden=8, seed=seed)
    attack, std = build(name, actor, critic, dm, da, seed=seed, obs_dim=obs_dim)
    td = batch_td(tuple(lead), obs_dim, goal_dim, seed=seed)
    s = td["observation"]
    with torch.no_grad():
        s_t = attack.perturb(td)["observation"]
    assert s_t.shape == s.shape and torch.isfinite(s_t).all()
    if name == "pgd":
        assert ((s_t - s).abs() <= bound(dm * std)).all()
        return
    delta = attack.last_delta
    assert delta.shape == (*lead, 2 * obs_dim)
    P = attack.perturbation if name != "mixed" else attack.whitebox.perturbation
    flat = delta.reshape(-1, 2 * obs_dim)
    norms = P.norms(flat, (obs_dim,))
    assert (norms[:, 0] <= bound(dm)).all() and (norms[:, 1] <= bound(da)).all()
    expected = P.apply({"observation": s.reshape(-1, obs_dim)}, flat, (obs_dim,))
    torch.testing.assert_close(s_t.reshape(-1, obs_dim), expected["observation"])


@pytest.mark.parametrize("name", sorted(ATTACKS))
def test_zero_budget_is_identity(name):
    actor, critic = small_policy()
    attack, _ = build(name, actor, critic, 0.0, 0.0)
    td = batch_td((5,))
    with torch.no_grad():
        out = attack.perturb(td)["observation"]
    assert torch.equal(out, td["observation"])


# --------------------------------------------------------------------------- strength
def test_whitebox_beats_uniform_random(reach):
    _, actor, _, _, states = reach
    wb = WhiteBoxAttack(actor, 0.05, 0.01, seed=0)
    rnd = RandomAttack(actor, 0.05, 0.01, seed=0)
    with torch.no_grad():
        f_wb = wb.divergence(states, wb.perturb(states))
        f_rnd = rnd.divergence(states, rnd.perturb(states))
    assert f_wb.mean() > 2 * f_rnd.mean()       # measured: ~3.8x
    assert (f_wb > f_rnd).float().mean() > 0.8


def test_whitebox_paper_step_rule_runs_and_is_feasible(reach):
    _, actor, _, _, states = reach
    wb = WhiteBoxAttack(actor, 0.05, 0.01, seed=0, step_rule="paper")
    with torch.no_grad():
        wb.perturb(states)
    assert wb.perturbation.is_feasible(wb.last_delta, (6,)).all()


def test_whitebox_dual_rises_only_when_violated():
    actor, _ = small_policy()
    td = batch_td((16,))
    # big steps leave the ball: the duals must become positive
    wb = WhiteBoxAttack(actor, 0.1, 0.1, seed=0, steps=5, step_size=2.0, step_rule="normalized")
    with torch.no_grad():
        wb.perturb(td)
    assert (wb.last_alpha > 0).all()
    # with projection after every step the constraint is never violated: duals stay ~0
    wb = WhiteBoxAttack(actor, 0.1, 0.1, seed=0, steps=5, step_size=2.0, project_every_step=True,
                        step_rule="normalized")
    with torch.no_grad():
        wb.perturb(td)
    assert (wb.last_alpha < 1e-6).all()   # (float rounding of the projected norm)


def test_blackbox_beats_random_search_at_equal_queries(reach):
    _, actor, _, _, states = reach
    bb = BlackBoxAttack(actor, 0.05, 0.01, seed=0, iterations=10)
    rs = RandomAttack(actor, 0.05, 0.01, seed=0, n_samples=10)
    with torch.no_grad():
        c0 = bb.n_policy_calls
        f_bb = bb.divergence(states, bb.perturb(states))
        q_bb = bb.n_policy_calls - c0 - 2   # minus divergence(): 2 calls
        c0 = rs.n_policy_calls
        f_rs = rs.divergence(states, rs.perturb(states))
        q_rs = rs.n_policy_calls - c0 - 2
    assert q_bb == q_rs == 11            # 10 probes + the clean action, batched
    assert f_bb.mean() > 1.6 * f_rs.mean()      # measured: 2.1x (1.4x with the old candidates)
    # also against random search on the balls' boundary (where uniform draws are weakest)
    rs_b = RandomAttack(actor, 0.05, 0.01, seed=0, n_samples=10, boundary=True)
    with torch.no_grad():
        f_rs_b = rs_b.divergence(states, rs_b.perturb(states))
    assert f_bb.mean() > 1.4 * f_rs_b.mean()    # measured: 1.84x
    torch.testing.assert_close(bb.last_f, f_bb)  # returns the best probe it evaluated


def test_gp_posterior_matches_gpytorch():
    """The fitted surrogate's marginal posterior is gpytorch's own q=1 posterior."""
    torch.manual_seed(0)
    n, i, c, d = 3, 5, 7, 4
    x, y, xc = torch.rand(n, i, d), torch.randn(n, i), torch.rand(n, c, d)
    gp = _FittedGP(n, 0.7, 1e-3, steps=0)
    gp.condition([x[..., :1], x[..., 1:]], y)          # blocks are concatenated
    with torch.no_grad():
        ref = gp.model(xc.transpose(0, 1).unsqueeze(-2))  # q=1 posterior per candidate
        mean, var = gp.posterior([xc[..., :1], xc[..., 1:]])
    torch.testing.assert_close(mean, ref.mean.squeeze(-1).T, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(var, ref.variance.squeeze(-1).T, atol=1e-4, rtol=1e-4)


def test_blackbox_default_picks_are_pinned():
    """Seed 7 picks the vertices the default path of Algorithm 1 found when they were
    recorded: a refactor of that path must not change what it finds. Code per
    state and ball: +-(coordinate + 1), the sign of the vertex."""
    actor, _ = small_policy(6, 3, 2, hidden=16)
    bb = BlackBoxAttack(actor, 0.2, 0.1, seed=7)
    with torch.no_grad():
        bb.perturb(batch_td((8,), 6, 3, seed=5))
    d = bb.last_delta.unflatten(-1, (2, 6))
    assert ((d != 0).sum(-1) == 1).all()                    # a vertex of each ball
    i = d.abs().argmax(-1)
    code = (i + 1) * d.gather(-1, i.unsqueeze(-1)).squeeze(-1).sign().long()
    assert code.tolist() == [[-4, 6], [-6, 6], [-5, -5], [-2, 3], [-5, 1], [4, -1],
                             [-1, -4], [-2, 4]]
    assert bb.last_history.argmax(-1).tolist() == [9, 3, 1, 9, 4, 4, 9, 3]


def test_blackbox_surrogates_share_one_loop():
    """The loop reads only a surrogate's posterior: the gpytorch surrogate without fitting
    (the same hyper-parameters) makes the same picks as the closed-form default, and with
    fitting it moves its hyper-parameters and still returns its best feasible probe."""
    actor, _ = small_policy(6, 3, 2, hidden=16)
    td = batch_td((16,), 6, 3, seed=2)
    made = []

    class Unfitted(BlackBoxAttack):
        def make_surrogate(self, n, lengthscale, device):
            made.append(_FittedGP(n, lengthscale, self.noise, 0, device))
            return made[-1]

    class Fitted(BlackBoxAttack):
        def make_surrogate(self, n, lengthscale, device):
            made.append(super().make_surrogate(n, lengthscale, device))
            return made[-1]

    kw = dict(seed=3, iterations=6, vertex_frac=0.5, local_frac=0.25)
    ref = BlackBoxAttack(actor, 0.2, 0.1, **kw)
    assert isinstance(ref.make_surrogate(4, 1.0, None), _MaternGP)
    alt = Unfitted(actor, 0.2, 0.1, **kw)
    with torch.no_grad():
        ref.perturb(td)
        alt.perturb(td)
    assert torch.equal(ref.last_delta, alt.last_delta)
    fit = Fitted(actor, 0.2, 0.1, fit_steps=5, **kw)
    with torch.no_grad():
        f = fit.divergence(td)
    start, fitted = (gp.model.covar_module.base_kernel.lengthscale for gp in made)
    assert isinstance(made[-1], _FittedGP)
    assert start.shape == fitted.shape == (16, 1, 1) and not torch.allclose(start, fitted)
    assert fit.perturbation.is_feasible(fit.last_delta, (6,)).all()
    torch.testing.assert_close(fit.last_f, f)


def test_blockwise_matern_posterior_matches_gpytorch():
    from rgcrl_trl.attacks.blackbox import _matern52_posterior

    torch.manual_seed(1)
    n, i, c, d = 4, 6, 9, 5
    x, y, xc = torch.rand(n, i, d) * 2 - 1, torch.randn(n, i), torch.rand(n, c, d) * 2 - 1
    lik = gpytorch.likelihoods.GaussianLikelihood(batch_shape=torch.Size([n]))
    model = _BatchGP(x, y, lik, torch.Size([n]))
    model.covar_module.base_kernel.lengthscale = 0.6
    lik.noise = 1e-3
    model.eval()
    lik.eval()
    with torch.no_grad():
        ref = model(xc.transpose(0, 1).unsqueeze(-2))
        ls = float(model.covar_module.base_kernel.lengthscale.mean())
        noise = float(lik.noise.mean())
        scale = float(model.covar_module.outputscale.mean())
        mean, var = _matern52_posterior([x[..., :2], x[..., 2:]], y, [xc[..., :2], xc[..., 2:]],
                                        ls, scale, noise)
        # a block given as (e, s), standing for the candidates e * s
        s = torch.rand(n, c, 1) + 0.5
        mean2, var2 = _matern52_posterior([x[..., :2], x[..., 2:]], y,
                                          [xc[..., :2], (xc[..., 2:] / s, s)], ls, scale, noise)
    torch.testing.assert_close(mean, ref.mean.squeeze(-1).T, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(var, ref.variance.squeeze(-1).T, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(mean2, mean, atol=1e-5, rtol=1e-4)
    torch.testing.assert_close(var2, var, atol=1e-5, rtol=1e-4)


def test_unit_ball_draws_are_uniform_in_the_ball():
    from rgcrl_trl.attacks.blackbox import _unit_l1_ball

    g = torch.Generator().manual_seed(0)
    z = _unit_l1_ball((200_000,), 3, g)
    assert (z.abs().sum(-1) <= 1 + 1e-6).all()
    # uniform in the 3-d cross-polytope: P(||z||_1 <= r) = r^3, every orthant equally likely
    for r in (0.5, 0.8):
        assert abs(float((z.abs().sum(-1) <= r).float().mean()) - r ** 3) < 0.005
    orthant = ((z > 0).long() * torch.tensor([1, 2, 4])).sum(-1)
    assert (torch.bincount(orthant, minlength=8).float() / len(z) - 1 / 8).abs().max() < 0.005
    ref = sample_l1_ball((200_000,), 3, 1.0, generator=g)
    assert abs(float(ref[:, 0].abs().mean() - z[:, 0].abs().mean())) < 0.005


def test_critic_attack_lowers_q():
    actor, critic = small_policy()
    td = batch_td((32,))
    attack = CriticAttack(actor, critic, 0.3, 0.3, seed=0, steps=5)
    with torch.no_grad():
        s_t = attack.perturb(td)["observation"]
        q_clean = critic(td.clone().update(actor(td.clone())))["state_action_value"]
        a_t = actor(td.clone().set("observation", s_t))["action"]
        q_att = critic(td.clone().set("action", a_t))["state_action_value"]
    assert q_att.mean() < q_clean.mean()


# --------------------------------------------------------------------------- gradients
@pytest.mark.parametrize("name", ["whitebox", "blackbox", "mixed", "pgd", "critic"])
@pytest.mark.parametrize("mode", ["no_grad", "inference_mode", "grad"])
def test_no_gradient_reaches_the_policy(name, mode):
    actor, critic = small_policy()
    attack, _ = build(name, actor, critic, 0.2, 0.2)
    before = [p.detach().clone() for p in [*actor.parameters(), *critic.parameters()]]
    ctx = {"no_grad": torch.no_grad, "inference_mode": torch.inference_mode,
           "grad": torch.enable_grad}[mode]
    with ctx():
        td = batch_td((6,))
        out = attack(td)
    assert not out["observation_perturbed"].requires_grad
    for p, b in zip([*actor.parameters(), *critic.parameters()], before):
        assert p.grad is None
        assert torch.equal(p, b)
    assert not (out["observation_perturbed"] == td["observation"]).all()
    assert list(attack.parameters()) == [] and attack.state_dict() == {}


# --------------------------------------------------------------------------- seeding
@pytest.mark.parametrize("name", sorted(ATTACKS))
def test_seeded_runs_repeat_exactly(name):
    actor, critic = small_policy()
    td = batch_td((6,))
    outs = []
    for _ in range(2):
        attack, _ = build(name, actor, critic, 0.2, 0.2, seed=123)
        with torch.no_grad():
            outs.append([attack.perturb(td)["observation"] for _ in range(3)])
    for a, b in zip(*outs):
        assert torch.equal(a, b)
    # a torch.Generator works too, and torch.manual_seed governs the default
    g1, g2 = torch.Generator().manual_seed(7), torch.Generator().manual_seed(7)
    a1 = make_attack("random", actor, generator=g1, delta_m=0.2, delta_a=0.2).perturb(td)
    a2 = make_attack("random", actor, generator=g2, delta_m=0.2, delta_a=0.2).perturb(td)
    torch.manual_seed(3)
    b1 = make_attack("random", actor, delta_m=0.2, delta_a=0.2).perturb(td)
    torch.manual_seed(3)
    b2 = make_attack("random", actor, delta_m=0.2, delta_a=0.2).perturb(td)
    assert torch.equal(a1["observation"], a2["observation"])
    assert torch.equal(b1["observation"], b2["observation"])


# --------------------------------------------------------------------------- mixed
def test_mixed_draws_and_records_kind():
    actor, _ = small_policy()
    td = batch_td((4,))
    wb = RandomAttack(actor, 0.1, 0.1, seed=1)   # cheap stand-ins: the mix is what is tested
    bb = RandomAttack(actor, 0.1, 0.1, seed=2, boundary=True)
    for omega, kind in ((0.0, "whitebox"), (1.0, "blackbox")):
        m = MixedAttack(wb, bb, omega, seed=0)
        m.perturb(td)
        assert m.last_kind == kind and m.last_blackbox.shape == (4,)
    m = MixedAttack(wb, bb, 0.1, seed=0, kind_key="attack_blackbox")
    kinds = []
    for _ in range(400):
        out = m(td.clone())
        kinds.append(m.last_kind)
        assert out["attack_blackbox"].shape == (4, 1)
        assert out["attack_blackbox"].all() == (m.last_kind == "blackbox")
    assert set(kinds) == {"whitebox", "blackbox"}               # one kind per call
    assert abs(kinds.count("blackbox") / 400 - 0.1) < 0.05
    m = MixedAttack(wb, bb, 0.5, seed=0, draw="sample")
    out = m.perturb(batch_td((64,)))
    assert m.last_kind == "both" and 0 < m.last_blackbox.sum() < 64
    on_boundary = bb.perturbation.norms(m.last_delta, (4,))[:, 0] > 0.1 * (1 - 1e-4)
    assert torch.equal(on_boundary, m.last_blackbox)            # each sample got its own kind


def test_mixed_per_call_is_exactly_the_drawn_attack():
    # draw="call" hands the whole batch to the attack drawn: the same perturbation and Delta
    # as that attack alone with the same generator state
    actor, _ = small_policy()
    td = batch_td((6,))
    settings = {"whitebox": (1, {"steps": 1, "restarts": 2}), "blackbox": (2, {"iterations": 2})}

    def make(kind):
        seed, kw = settings[kind]
        return make_attack(kind, actor, seed=seed, delta_m=0.1, delta_a=0.1, **kw)
    for omega, alone in ((0.0, "whitebox"), (1.0, "blackbox")):
        ref = make(alone)
        m = MixedAttack(make("whitebox"), make("blackbox"), omega, seed=0)
        for _ in range(2):   # the sub-attack's generator advances the same way
            got, want = m.perturb(td)["observation"], ref.perturb(td)["observation"]
            assert torch.equal(got, want)
            assert torch.equal(m.last_delta, ref.last_delta)
            assert m.last_kind == alone and m.last_blackbox.shape == (6,)


# --------------------------------------------------------------------------- faces
def test_loss_side_module_keeps_clean_observation():
    actor, _ = small_policy()
    td = batch_td((2, 3))                                        # [B, T] leading shape works
    clean = td["observation"].clone()
    attack = make_attack("whitebox", actor, seed=0, delta_m=0.1, delta_a=0.1, steps=2)
    out = attack(td)
    assert out is td and torch.equal(td["observation"], clean)
    assert td["observation_perturbed"].shape == clean.shape
    assert not torch.equal(td["observation_perturbed"], clean)
    assert attack.in_keys == ["observation", "desired_goal"]
    assert attack.out_keys == ["observation_perturbed"]
    custom = make_attack("random", actor, seed=0, out_keys=["s_tilde"], delta_key="delta")
    out = custom(batch_td((3,)))
    assert "s_tilde" in out.keys() and out["delta"].shape == (3, 8)
    torch.testing.assert_close(out["s_tilde"], custom.perturbation.apply(
        {"observation": out["observation"]}, out["delta"], (4,))["observation"])
    with pytest.raises(ValueError, match="delta_key"):
        make_attack("pgd", actor, std=torch.ones(4), delta_key="delta")


def test_divergence_matches_eq4():
    actor, _ = small_policy()
    td = batch_td((5,))
    s_t = td["observation"] + 0.1
    f = PolicyDivergence(actor)(td, {"observation": s_t})
    a = actor(td.clone())["action"]
    a_t = actor(td.clone().set("observation", s_t))["action"]
    torch.testing.assert_close(f, (a - a_t).norm(dim=-1))


def test_observation_attack_env(reach):
    from rgcrl_trl.envs import make_env
    _, actor, critic, normalizer, _ = reach
    attack = make_attack("mixed", actor, seed=0, delta_m=0.05, delta_a=0.01,
                         whitebox=dict(steps=3), blackbox=dict(iterations=3, n_candidates=16))
    transform = ObservationAttack(attack, divergence_key="attack_f")
    env = TransformedEnv(make_env("Reach", seed=0), transform)
    check_env_specs(env)
    assert "observation_clean" in env.observation_spec.keys()
    assert list(env.parameters()) == [] and env.state_dict() == {}
    assert transform.policy is actor
    with torch.no_grad():
        r = env.rollout(5, actor, break_when_any_done=False)
    for prefix in ((), ("next",)):                                 # reset and step outputs
        s, s_t = r[(*prefix, "observation_clean")], r[(*prefix, "observation")]
        assert not torch.equal(s, s_t)
        # ||s~ - s||_1 = ||(Dm - 1) s + Da||_1 <= delta_m ||s||_inf + delta_a
        assert ((s_t - s).abs().sum(-1) <= bound(0.05 * s.abs().amax(-1) + 0.01)).all()
    # the reset output is perturbed too, and f recorded equals Eq. 4 on the clean state
    td = env.reset()
    assert not torch.equal(td["observation"], td["observation_clean"])
    f = PolicyDivergence(actor)(td.clone().set("observation", td["observation_clean"]),
                                {"observation": td["observation"]})
    torch.testing.assert_close(f.reshape(1), td["attack_f"])


def test_factory_names_and_errors():
    actor, critic = small_policy()
    with pytest.raises(ValueError, match="valid attacks are"):
        make_attack("fgsm", actor)
    with pytest.raises(ValueError, match="critic="):
        make_attack("critic", actor)
    with pytest.raises(ValueError, match="std="):
        make_attack("pgd", actor)
    with pytest.raises(ValueError, match="does not read"):
        make_attack("random", actor, keys="achieved_goal")
    assert sorted(ATTACKS) == sorted(
        ["random", "gaussian", "whitebox", "blackbox", "mixed", "pgd", "critic", "vertex",
         "strongest"])
    for name in ATTACKS:
        a = make_attack(name, actor, critic=critic, std=torch.ones(4), seed=0)
        assert type(a).__name__.lower().startswith(
            {"random": "random", "gaussian": "gaussian", "whitebox": "whitebox",
             "blackbox": "blackbox", "mixed": "mixed", "pgd": "pgd", "critic": "critic",
             "vertex": "vertex", "strongest": "strongest"}[name])
    m = make_attack("mixed", actor, seed=0, delta_m=0.2, omega=0.3, whitebox=dict(steps=4),
                    blackbox=dict(iterations=5))
    assert m.omega == 0.3 and m.whitebox.steps == 4 and m.blackbox.iterations == 5
    assert m.whitebox.perturbation.delta_m == m.blackbox.perturbation.delta_m == 0.2


def test_pgd_reads_normalizer_std(reach):
    _, actor, _, normalizer, states = reach
    attack = make_attack("pgd", actor, std=normalizer, eps=0.1, seed=0, steps=3)
    with torch.no_grad():
        s_t = attack.perturb(states)["observation"]
    std = normalizer.obs.std
    assert ((s_t - states["observation"]).abs() <= bound(0.1 * std)).all()
    assert math.isclose(float(((s_t - states["observation"]).abs() / std).max()), 0.1,
                        rel_tol=1e-3)


# --------------------------------------------------------------------------- exact budgets, far inputs
@settings(max_examples=40, deadline=None)
@given(d=st.integers(1, 40), n=st.integers(1, 6), seed=st.integers(0, 10_000),
       scale=st.sampled_from([1e2, 1e3, 1e4]), r=st.sampled_from([1e-3, 2e-3, 0.2, 1.0, 10.0]))
def test_projection_holds_the_radius_for_far_away_inputs(d, n, seed, scale, r):
    """float32 inputs far outside the ball: theta = (cumsum - r) / rho used to cancel r
    (|x| ~ 100, r = 0.002 came out 0.7 % outside); the result must be inside to 1e-6."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(n, d, generator=g) * scale
    w = project_l1_ball(x, r)
    assert (w.abs().sum(-1) <= r * (1 + 1e-6)).all()
    # still the projection: the float64 solution of the same problem, to float32 accuracy
    w64 = project_l1_ball(x.double(), r)
    torch.testing.assert_close(w.double(), w64, atol=1e-6 * r + 1e-9, rtol=1e-5)


@pytest.mark.parametrize("name,kwargs", [
    ("whitebox", {}), ("whitebox", dict(step_rule="normalized", steps=3)),
    ("whitebox", dict(step_rule="paper", eta=10.0, steps=3)),   # the overshooting case
    ("whitebox", dict(step_rule="jacobian")), ("whitebox", dict(step_rule="jacobian", candidates=3)),
    ("blackbox", FAST_BB), ("blackbox", dict(fit_steps=2, **FAST_BB)),
    ("random", dict(n_samples=3)), ("gaussian", {}), ("vertex", {}),
    ("critic", dict(steps=3, step_rule="paper", eta=10.0)),
    ("mixed", dict(whitebox=dict(steps=2), blackbox=FAST_BB, omega=0.5, draw="sample"))])
@pytest.mark.parametrize("obs_scale", [1.0, 1e3])
@pytest.mark.parametrize("dm,da", [(0.002, 0.002), (0.2, 0.2), (0.0, 2.0)])
def test_every_attack_holds_both_budgets_to_1e6_relative(name, kwargs, obs_scale, dm, da):
    actor, critic = small_policy(6, 3, 2, hidden=8)
    td = batch_td((32,), 6, 3)
    td["observation"] = td["observation"] * obs_scale
    attack = make_attack(name, actor, seed=0, critic=critic, delta_m=dm, delta_a=da, **kwargs)
    with torch.no_grad():
        attack.perturb(td)
    P = attack.perturbation if name != "mixed" else attack.whitebox.perturbation
    norms = P.norms(attack.last_delta, (6,))
    assert (norms[:, 0] <= dm * (1 + 1e-6)).all(), float(norms[:, 0].max())
    assert (norms[:, 1] <= da * (1 + 1e-6)).all(), float(norms[:, 1].max())


# --------------------------------------------------------------------------- vertices
def _linear_policy(obs_dim=5, goal_dim=2, act_dim=3, seed=0):
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        lin = nn.Linear(obs_dim + goal_dim, act_dim)

    class _Lin(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = lin

        def forward(self, obs, goal):
            return self.lin(torch.cat([obs, goal], -1))
    return TensorDictModule(_Lin(), ["observation", "desired_goal"], ["action"])


def test_vertex_oracle_is_the_linear_maximiser_over_the_set():
    """<g, oracle(g)> equals the max of <g, v> over every vertex (enumerated) and beats
    every random feasible point."""
    P = PerturbationSet(0.3, 0.05)
    g = torch.randn(64, 10, generator=torch.Generator().manual_seed(0))
    v = P.vertex_oracle(g, (5,))
    assert P.is_feasible(v, (5,), rtol=0, atol=0).all()
    verts = make_attack("vertex", _linear_policy(), delta_m=0.3, delta_a=0.05).vertices((5,))
    assert verts.shape == (10 * 10, 10)
    best = (g @ verts.T).max(-1).values
    torch.testing.assert_close((g * v).sum(-1), best)
    pts = P.sample((200, 64), (5,), generator=torch.Generator().manual_seed(1))
    assert ((g * pts).sum(-1) <= best + 1e-6).all()


def test_vertex_attack_is_the_exact_optimum_for_a_linear_policy():
    """For a linear policy f is convex: the vertex enumeration is never beaten, by the
    white-box (every rule), by random search or by the black-box, state by state."""
    actor = _linear_policy()
    td = batch_td((48,), 5, 2)
    budget = dict(delta_m=0.2, delta_a=0.1)
    ref = make_attack("vertex", actor, seed=0, **budget)
    with torch.no_grad():
        opt = ref.divergence(td)
        torch.testing.assert_close(ref.last_f, opt)
        for name, kw in (("whitebox", {}), ("whitebox", dict(step_rule="normalized")),
                         ("random", dict(n_samples=200)), ("blackbox", FAST_BB)):
            f = make_attack(name, actor, seed=1, **budget, **kw).divergence(td)
            assert (f <= opt * (1 + 1e-5) + 1e-7).all(), name


def test_frank_wolfe_steps_ascend_on_a_linear_policy_and_beat_the_lagrangian(reach):
    """Each vertex step is an ascent for a convex f (J=3 >= J=1 per state); on a policy
    network the vertex rule is stronger than ten Lagrangian steps, at a budget where the
    network is close to linear."""
    actor = _linear_policy()
    td = batch_td((64,), 5, 2)
    budget = dict(delta_m=0.2, delta_a=0.1)
    with torch.no_grad():
        f1 = make_attack("whitebox", actor, seed=3, steps=1, **budget).divergence(td)
        f3 = make_attack("whitebox", actor, seed=3, steps=3, **budget).divergence(td)
    assert (f3 >= f1 - 1e-7).all()
    _, net, _, _, states = reach
    budget = dict(delta_m=0.002, delta_a=0.002)
    with torch.no_grad():
        opt = make_attack("vertex", net, **budget).divergence(states).mean()
        fw = make_attack("whitebox", net, seed=0, **budget).divergence(states).mean()
        lag = make_attack("whitebox", net, seed=0, step_rule="normalized", steps=10,
                          **budget).divergence(states).mean()
    assert fw >= 0.85 * opt, float(fw / opt)         # measured: 0.88 (this random Reach policy)
    assert fw > 1.2 * lag, float(fw / lag)            # measured: 1.46x


def test_jacobian_rule_is_the_exact_optimum_for_a_linear_policy():
    """For a linear policy the linearised f is f: the Jacobian rule's pick equals the vertex
    enumeration's optimum state by state (two balls: the Gram scoring; one ball: a zero
    budget), from one policy call, without evaluating f."""
    actor = _linear_policy()
    td = batch_td((48,), 5, 2)
    for budget in (dict(delta_m=0.2, delta_a=0.1), dict(delta_m=0.0, delta_a=0.1),
                   dict(delta_m=0.3, delta_a=0.0)):
        with torch.no_grad():
            opt = make_attack("vertex", actor, **budget).divergence(td)
            jac = make_attack("whitebox", actor, step_rule="jacobian", **budget)
            d = jac.perturb(td)
            assert jac.n_policy_calls == 1                       # no clean forward, no check
            f = jac.divergence(td, d)
        torch.testing.assert_close(f, opt, rtol=1e-5, atol=1e-7)
        assert jac.perturbation.is_feasible(jac.last_delta, (5,), rtol=1e-6, atol=0).all()


def test_jacobian_rule_candidates_and_several_keys(reach):
    """On a network, K > 1 candidates checked with f are never worse than the linear optimum,
    state by state; with two perturbed keys (four balls) block-coordinate ascent reaches
    the vertex optimum of a linear policy on most states; bad arguments are named."""
    _, actor, _, _, states = reach
    budget = dict(delta_m=0.002, delta_a=0.002)
    with torch.no_grad():
        f1 = make_attack("whitebox", actor, step_rule="jacobian", **budget).divergence(states)
        f4 = make_attack("whitebox", actor, step_rule="jacobian", candidates=4,
                         **budget).divergence(states)
    assert (f4 >= f1 - 1e-7).all() and f4.mean() > f1.mean()

    class _Lin2(nn.Module):
        def __init__(self):
            super().__init__()
            self.lin = nn.Linear(3 + 2 + 2, 3)

        def forward(self, obs, goal, ach):
            return self.lin(torch.cat([obs, goal, ach], -1))
    with torch.random.fork_rng():
        torch.manual_seed(0)
        lin2 = TensorDictModule(_Lin2(), ["observation", "desired_goal", "achieved_goal"],
                                ["action"])
    g = torch.Generator().manual_seed(3)
    td = TensorDict(observation=torch.randn(64, 3, generator=g),
                    desired_goal=torch.randn(64, 2, generator=g),
                    achieved_goal=torch.randn(64, 2, generator=g), batch_size=[64])
    kw = dict(delta_m=0.2, delta_a=0.1, keys=["observation", "achieved_goal"])
    with torch.no_grad():
        opt = make_attack("vertex", lin2, **kw).divergence(td)
        jac = make_attack("whitebox", lin2, step_rule="jacobian", **kw)
        f = jac.divergence(td)
    assert jac.perturbation.is_feasible(jac.last_delta, (3, 2), rtol=1e-6, atol=0).all()
    assert (f <= opt * (1 + 1e-5)).all()
    assert float((f >= opt * (1 - 1e-5)).float().mean()) >= 0.9   # measured: 1.0
    with pytest.raises(ValueError, match="candidates=2"):
        make_attack("whitebox", lin2, step_rule="jacobian", candidates=2, **kw).perturb(td)
    with pytest.raises(ValueError, match="candidates"):
        WhiteBoxAttack(lin2, step_rule="jacobian", candidates=0)


def test_mixed_attack_lets_the_jacobian_white_box_skip_the_clean_forward(reach):
    """The mixed attack computes pi(s||g) only for the sub-attack drawn that needs it: a
    Jacobian white-box call is one policy call, a black-box call still gets its clean action."""
    _, actor, _, _, states = reach
    for omega, calls in ((0.0, 1), (1.0, 1 + FAST_BB["iterations"])):
        mixed = make_attack("mixed", actor, seed=0, delta_m=0.002, delta_a=0.002, omega=omega,
                            whitebox=dict(step_rule="jacobian"), blackbox=FAST_BB)
        with torch.no_grad():
            mixed.perturb(states)
        assert mixed.n_policy_calls == calls, (omega, mixed.n_policy_calls)


def test_vertex_attack_refuses_a_blown_up_set():
    actor = _linear_policy()
    with pytest.raises(ValueError, match="max_vertices"):
        make_attack("vertex", actor, delta_m=0.1, delta_a=0.1, max_vertices=10).perturb(
            batch_td((2,), 5, 2))
    with pytest.raises(ValueError, match="chunk"):
        make_attack("vertex", actor, chunk=0)


def test_frank_wolfe_restarts_keep_the_best_start_per_state(reach):
    """R starts run as one batch of R * N rows and the best is kept per state: identical
    starts give exactly the single-start result (rows are matched to their state), random
    starts a stronger attack on average, always feasible."""
    _, actor, _, _, states = reach
    budget = dict(delta_m=0.002, delta_a=0.002)
    with torch.no_grad():
        same = [make_attack("whitebox", actor, steps=1, restarts=r, random_start=False,
                            **budget) for r in (1, 3)]
        torch.testing.assert_close(same[0].perturb(states)["observation"],
                                   same[1].perturb(states)["observation"])
        two = make_attack("whitebox", actor, seed=5, steps=1, restarts=2, **budget)
        f2 = two.divergence(states)
        f1 = make_attack("whitebox", actor, seed=5, steps=1, **budget).divergence(states)
    assert two.perturbation.is_feasible(two.last_delta, (6,)).all()
    assert f2.mean() > f1.mean()
    with pytest.raises(ValueError, match="restarts"):
        WhiteBoxAttack(actor, restarts=0)


def test_critic_attack_vertex_rule_lowers_q_more_than_one_normalized_step():
    actor, critic = small_policy()
    td = batch_td((64,))
    budget = dict(delta_m=0.2, delta_a=0.2)
    fw = CriticAttack(actor, critic, seed=0, steps=2, step_rule="frank_wolfe", **budget)
    nm = CriticAttack(actor, critic, seed=0, steps=1, step_rule="normalized", **budget)
    with torch.no_grad():
        s_fw, s_nm = fw.perturb(td)["observation"], nm.perturb(td)["observation"]
    q0 = fw.q_value(td, {"observation": td["observation"]}, fw.perturbation.zeros(64, (4,)), (4,))
    q_fw = fw.q_value(td, {"observation": td["observation"]}, fw.last_delta, (4,))
    q_nm = nm.q_value(td, {"observation": td["observation"]}, nm.last_delta, (4,))
    assert fw.perturbation.is_feasible(fw.last_delta, (4,)).all()
    assert (q_fw <= q0 + 1e-6).all() and q_fw.mean() < q_nm.mean()


def test_strongest_is_never_weaker_than_any_member_state_by_state(reach):
    _, actor, _, _, states = reach
    budget = dict(delta_m=0.002, delta_a=0.002)
    strongest = make_attack("strongest", actor, seed=0, **budget)
    with torch.no_grad():
        f = strongest.divergence(states)
    assert set(strongest.last_member_f) == {"whitebox", "vertex", "pgd", "random_search",
                                            "random_vertex_search", "blackbox"}
    for name, fm in strongest.last_member_f.items():
        assert (f >= fm - 1e-7).all(), name
    assert strongest.perturbation.is_feasible(strongest.last_delta, (6,)).all()
    # and at least as strong as the Table II mixed attack's white-box run on its own
    with torch.no_grad():
        f_wb = make_attack("whitebox", actor, seed=0, restarts=2, steps=1, **budget
                           ).divergence(states)
    assert f.mean() >= f_wb.mean()
    with pytest.raises(ValueError, match="searches"):
        from rgcrl_trl.attacks import StrongestAttack
        StrongestAttack(actor, **budget, members={
            "w": make_attack("whitebox", actor, delta_m=0.1, delta_a=0.002)})


# --------------------------------------------------------------------------- the set's plumbing
def test_perturbation_set_builds_on_the_requested_device_and_dtype():
    """Every tensor the set builds lands on the device and dtype asked for. The meta device
    stands in for an accelerator: a tensor left on the CPU shows up (or fails to mix)."""
    from rgcrl_trl.attacks.perturbation import sample_l1_vertices
    P = PerturbationSet(0.1, 0.05)
    assert P.radius_vector((4,), device="meta").device.type == "meta"
    assert P.radii((4,), device="meta").device.type == "meta"
    assert P.is_feasible(torch.zeros(3, 8, device="meta"), (4,)).device.type == "meta"
    for vertices in (False, True):
        draw = P.sample(3, (4,), vertices=vertices, device="meta")
        assert draw.device.type == "meta" and draw.shape == (3, 8)
        seeded = P.sample(3, (4,), vertices=vertices, dtype=torch.float64,
                          generator=torch.Generator().manual_seed(0))
        assert seeded.dtype == torch.float64
    assert sample_l1_vertices((5,), 3, 0.2, device="meta").device.type == "meta"
    assert P.radius_vector((4,), dtype=torch.float64).dtype == torch.float64
    assert P.radii((4,), dtype=torch.float64).dtype == torch.float64


def test_vertex_draws_are_the_documented_formula():
    """``sample_l1_vertices``: coordinate ``floor(u_0 d)``, sign ``-`` iff ``u_1 < 0.5``, from
    one ``rand(*shape, 2)`` in the requested dtype; it also draws without a generator."""
    from rgcrl_trl.attacks.perturbation import sample_l1_vertices
    d, r = 7, 0.3
    out = sample_l1_vertices((8, 8), d, r, generator=torch.Generator().manual_seed(3),
                             dtype=torch.float64)
    u = torch.rand(8, 8, 2, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    expected = torch.zeros(8, 8, d, dtype=torch.float64)
    for m in range(8):
        for n in range(8):
            expected[m, n, int(u[m, n, 0] * d)] = -r if u[m, n, 1] < 0.5 else r
    assert torch.equal(out, expected)
    seeded = sample_l1_vertices((5,), 3, 0.2, generator=torch.Generator().manual_seed(3),
                                device="meta")        # drawn on the generator's device, then moved
    assert seeded.device.type == "meta"
    free = sample_l1_vertices((5,), 3, 0.2)           # the global RNG
    assert free.shape == (5, 3) and torch.equal((free != 0).sum(-1), torch.ones(5, dtype=torch.long))
    torch.testing.assert_close(free.abs().sum(-1), torch.full((5,), 0.2))


def test_sample_draws_inside_by_default_and_passes_boundary_vertices_and_generator_on():
    P = PerturbationSet(0.1, 0.05)
    radii = P.radii((6,))
    inside = P.norms(P.sample(256, (6,), generator=torch.Generator().manual_seed(0)), (6,))
    assert (inside < radii * (1 - 1e-3)).float().mean() > 0.9   # uniform in the ball: rarely on it
    on = P.norms(P.sample(256, (6,), boundary=True, generator=torch.Generator().manual_seed(0)), (6,))
    torch.testing.assert_close(on, radii.expand(256, 2))
    draws = [P.sample(16, (6,), vertices=True, generator=torch.Generator().manual_seed(s))
             for s in (5, 5, 6)]
    assert torch.equal(draws[0], draws[1]) and not torch.equal(draws[0], draws[2])
    assert torch.equal((draws[0] != 0).sum(-1), torch.full((16,), 2))   # one vertex per ball
    default = P.sample(256, (6,), generator=torch.Generator().manual_seed(0))
    assert ((default != 0).sum(-1) > 2).all()                          # not vertices


def test_vertex_oracle_sends_a_zero_gradient_to_plus_r_e1():
    P = PerturbationSet(0.1, 0.05)
    v = P.vertex_oracle(torch.zeros(2, 8), (4,))
    expected = torch.zeros(2, 8)
    expected[:, 0], expected[:, 4] = 0.1, 0.05
    assert torch.equal(v, expected)


def test_set_methods_take_leading_dims():
    """``(*N, size)`` inputs give what the flattened ``(N, size)`` ones give, reshaped."""
    g = torch.Generator().manual_seed(0)
    P = PerturbationSet(0.1, 0.05)
    grad = torch.randn(2, 3, 8, generator=g)
    flat = P.vertex_oracle(grad.reshape(6, 8), (4,)).reshape(2, 3, 8)
    assert torch.equal(P.vertex_oracle(grad, (4,)), flat)
    delta = torch.cat([flat[:, :2], 1.5 * flat[:, 2:]], 1)     # the third row outside
    feasible = P.is_feasible(delta, (4,))
    assert feasible.shape == (2, 3)
    assert torch.equal(feasible, torch.tensor([[True, True, False]] * 2))
    two = PerturbationSet(0.1, 0.05, keys=["a", "b"])
    per_block = torch.randn(2, 3, 4, generator=g)
    expanded = two.block_expand(per_block, (2, 3))
    assert torch.equal(expanded, two.block_expand(per_block.reshape(6, 4), (2, 3)).reshape(2, 3, 10))
    assert torch.equal(expanded[..., 4:7], per_block[..., 2:3].expand(2, 3, 3))


def test_projection_sums_many_large_active_entries_in_float64():
    """All 40 entries near 100 and active: their float32 sum would put theta ~1e-5 off,
    far more than the float64 solution's error (checked against the bisection reference)."""
    g = torch.Generator().manual_seed(1)
    signs = torch.where(torch.rand(4, 40, generator=g) < 0.5, -1.0, 1.0)
    x = (100 + 1e-3 * torch.randn(4, 40, generator=g)) * signs
    w = project_l1_ball(x, 0.002)
    for i in range(4):
        torch.testing.assert_close(w[i].double(), _bisection_projection(x[i], 0.002),
                                   atol=1e-9, rtol=0)


def test_set_errors_name_the_problem():
    P = PerturbationSet(0.1, 0.05)
    with pytest.raises(ValueError, match=r"^got 2 feature sizes for keys \['observation'\]$"):
        P.block_sum(torch.zeros(2, 8), (2, 2))
    with pytest.raises(ValueError, match=r"^project_l1_ball: x holds non-finite values \(inf or "
                                         r"nan\); the projection of such a point is undefined$"):
        project_l1_ball(torch.tensor([[float("inf"), 1.0]]), 1.0)


def test_block_sums_projection_and_zeros_take_leading_dims_devices_and_dtypes():
    g = torch.Generator().manual_seed(0)
    one, two = PerturbationSet(0.1, 0.05), PerturbationSet(0.1, 0.05, keys=["a", "b"])
    for P, dims in ((one, (4,)), (two, (2, 3))):
        x = torch.randn(2, 3, P.size(dims), generator=g)
        flat = x.reshape(6, -1)
        assert torch.equal(P.block_sum(x, dims), P.block_sum(flat, dims).reshape(2, 3, -1))
        torch.testing.assert_close(P.block_sum(x, dims)[..., 0], x[..., :dims[0]].sum(-1))
        assert torch.equal(P.project(x, dims), P.project(flat, dims).reshape(x.shape))
    zeros = one.zeros(3, (4,), device="meta", dtype=torch.float64)
    assert zeros.device.type == "meta" and zeros.dtype == torch.float64 and zeros.shape == (3, 8)


def test_ball_draws_are_the_documented_formula():
    """``sample_l1_ball``: ``E = -log(1 - u)`` from one ``rand(*shape, 2 d + 1)`` in the
    requested dtype, magnitudes ``E_1..E_d / (E_1 + .. + E_{d+1})`` (``/ (E_1 + .. + E_d)`` on
    the boundary), sign ``-`` iff ``u_{d+1+i} < 0.5``; it also draws without a generator."""
    d, r = 5, 0.3
    for boundary in (False, True):
        out = sample_l1_ball((4, 6), d, r, generator=torch.Generator().manual_seed(2),
                             boundary=boundary, dtype=torch.float64)
        u = torch.rand(4, 6, 2 * d + 1, generator=torch.Generator().manual_seed(2),
                       dtype=torch.float64)
        e = -torch.log1p(-u[..., :d + 1])
        denom = e[..., :d].sum(-1, keepdim=True) if boundary else e.sum(-1, keepdim=True)
        expected = torch.where(u[..., d + 1:] < 0.5, -1.0, 1.0) * e[..., :d] / denom * r
        torch.testing.assert_close(out, expected, rtol=1e-12, atol=0)
    free = sample_l1_ball((5,), 3, 0.2, boundary=True)    # the global RNG
    torch.testing.assert_close(free.abs().sum(-1), torch.full((5,), 0.2))


def test_set_defaults_and_block_layout():
    """The default budgets, and ``blocks``: per key a multiplicative then an additive block,
    laid end to end (three keys of different sizes)."""
    from rgcrl_trl.attacks.perturbation import Block
    default = PerturbationSet()
    assert (default.delta_m, default.delta_a, default.keys) == (0.05, 0.01, ["observation"])
    P = PerturbationSet(0.1, 0.05, keys=["a", ("n", "b"), "c"])
    assert P.blocks((2, 3, 1)) == [
        Block("a", "m", 0, 2, 0.1), Block("a", "a", 2, 4, 0.05),
        Block(("n", "b"), "m", 4, 7, 0.1), Block(("n", "b"), "a", 7, 10, 0.05),
        Block("c", "m", 10, 11, 0.1), Block("c", "a", 11, 12, 0.05)]
    with pytest.raises(ValueError, match=r"^got 2 feature sizes for keys \['observation'\]$"):
        default.blocks((2, 2))


def test_ball_draws_take_a_radius_per_draw_and_the_device_asked_for():
    radius = torch.rand(4, 6, generator=torch.Generator().manual_seed(0)) + 0.1
    on = sample_l1_ball((4, 6), 3, radius, boundary=True, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(on.abs().sum(-1), radius)
    moved = sample_l1_ball((5,), 3, 0.2, generator=torch.Generator().manual_seed(3), device="meta")
    assert moved.device.type == "meta" and moved.shape == (5, 3)


def test_set_refuses_bad_budgets_and_keys_naming_them():
    with pytest.raises(ValueError, match=r"^delta_m must be a finite number >= 0, got -1$"):
        PerturbationSet(delta_m=-1)
    with pytest.raises(ValueError, match=r"^delta_a must be a finite number >= 0, got nan$"):
        PerturbationSet(delta_a=float("nan"))
    with pytest.raises(ValueError, match=r"^keys must name at least one observation key$"):
        PerturbationSet(keys=[])
    with pytest.raises(ValueError, match=r"^keys must be distinct, got \['a', 'a'\]$"):
        PerturbationSet(keys=["a", "a"])
