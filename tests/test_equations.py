"""The paper's equations, each checked against numbers worked out here from first principles.

The expected values never come from the code under test: the networks are evaluated by hand
from their own parameter tensors (``x @ W.T + b``, ReLU, ``tanh``, the action box written
out below), and every target, mean, minimum and step is computed in the test. A loss that
reads one critic twice, a maximum for a minimum, an unclipped smoothing noise, a critic that
is not detached, a dual step of the wrong sign, or a budget on the wrong block fails here.

Eq. numbers are the paper's: 2 (the budgets), 4 (f), 14-17 (critic target and loss), 24-25
(actor loss), 26 (dual step).
"""
import copy
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Composite, Unbounded

from rgcrl_trl.attacks import PerturbationSet, PolicyDivergence, make_attack
from rgcrl_trl.models import make_actor_critic
from rgcrl_trl.objectives.rgcac import RGCACLoss, RGCACOptimizationStepper
from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss

OBS, GOAL, B = 4, 3, 6
LOW, HIGH = torch.tensor([-1.0, -0.5]), torch.tensor([1.0, 1.5])  # an asymmetric box
GAMMA, POLICY_NOISE, NOISE_CLIP, BETA = 0.9, 0.4, 0.25, 0.1


class _SpecEnv:
    """The specs the model factories read."""
    observation_spec = Composite(observation=Unbounded(shape=(OBS,)),
                                 desired_goal=Unbounded(shape=(GOAL,)))
    full_action_spec = Composite(action=Bounded(low=LOW, high=HIGH, shape=(2,)))


def hand_batch(seed=0):
    """A 6-sample batch; sample 2 is terminal, rewards are 0 or -1."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(B, OBS, generator=g)
    terminated = torch.zeros(B, 1, dtype=torch.bool)
    terminated[2] = True
    return TensorDict({
        "observation": obs, "desired_goal": torch.randn(B, GOAL, generator=g),
        "action": LOW + (HIGH - LOW) * torch.rand(B, 2, generator=g),
        "observation_perturbed": obs + 0.3 * torch.randn(B, OBS, generator=g),
        "next": {"observation": torch.randn(B, OBS, generator=g) * 1.5,
                 "desired_goal": torch.randn(B, GOAL, generator=g),
                 "reward": torch.tensor([[0.0], [-1.0], [-1.0], [0.0], [-1.0], [-1.0]]),
                 "done": terminated.clone(), "terminated": terminated},
    }, [B])


def make_loss(cls=RGCACLoss, **kw):
    """Project networks (one hidden layer of 8, normaliser fitted), targets moved away from
    the online networks so that reading the wrong set shows."""
    torch.manual_seed(0)
    actor, critic, normalizer = make_actor_critic(_SpecEnv(), hidden=(8,))
    g = torch.Generator().manual_seed(1)
    normalizer.update(TensorDict(observation=torch.randn(200, OBS, generator=g) * 2 + 0.5,
                                 desired_goal=torch.randn(200, GOAL, generator=g), batch_size=[200]))
    extra = dict(beta=BETA) if cls is RGCACLoss else {}
    loss = cls(actor, critic, action_spec=_SpecEnv.full_action_spec["action"], num_qvalue_nets=2,
               policy_noise=POLICY_NOISE, noise_clip=NOISE_CLIP, loss_function="l2",
               **extra, **kw)
    loss.make_value_estimator(gamma=GAMMA)
    with torch.no_grad():
        for params in (loss.target_actor_network_params, loss.target_qvalue_network_params):
            for k, p in params.items(True, True):
                if k[:2] == ("module", "mlp"):      # weights only: the box buffers stay
                    p.add_(0.1 * torch.randn(p.shape, generator=g))
        last = max(k for k in loss.target_actor_network_params.keys(True, True)
                   if k[:2] == ("module", "mlp"))[:3]
        for name in ("weight", "bias"):     # a saturated target actor: a' leaves the box
            loss.target_actor_network_params[(*last, name)].mul_(6.0)
        for k, p in loss.target_qvalue_network_params.items(True, True):
            if k[:2] == ("module", "mlp"):  # twin targets that cross: the same net, with
                p[1] = p[0] + (0.5 * torch.randn(p[0].shape, generator=g)  # other input weights
                               if k[2:] == ("0", "weight") else 0)
    return loss, normalizer


# ------------------------------------------------------------------ networks by hand
def _mlp(x, params, z=None):
    """The Linear/ReLU stack stored under ("module", "mlp", i) of ``params`` (critic ``z``)."""
    layers = sorted({int(k[2]) for k in params.keys(True, True)
                     if k[:2] == ("module", "mlp") and k[-1] == "weight"})
    for j, i in enumerate(layers):
        w, b = params["module", "mlp", str(i), "weight"], params["module", "mlp", str(i), "bias"]
        if z is not None:
            w, b = w[z], b[z]
        x = x @ w.T + b
        if j < len(layers) - 1:
            x = torch.relu(x)
    return x


def _norm(normalizer, obs, goal):
    o = ((obs - normalizer.obs.mean.float()) / normalizer.obs.std).clamp(-5, 5)
    g = ((goal - normalizer.goal.mean.float()) / normalizer.goal.std).clamp(-5, 5)
    return o, g


def pi(params, normalizer, obs, goal):
    """``a = (high - low) / 2 * tanh(MLP([s, g])) + (high + low) / 2``."""
    o, g = _norm(normalizer, obs, goal)
    return (HIGH - LOW) / 2 * torch.tanh(_mlp(torch.cat([o, g], -1), params)) + (HIGH + LOW) / 2


def q(params, z, normalizer, obs, goal, action):
    """``Q_z(s, a, g) = MLP_z([s, g, 2 a / (high - low)])``, shape ``[B]``."""
    o, g = _norm(normalizer, obs, goal)
    return _mlp(torch.cat([o, g, action * 2 / (HIGH - LOW)], -1), params, z).squeeze(-1)


def leaves(params):
    return [p for p in params.values(True, True) if p.requires_grad]


# ------------------------------------------------------------------ Eq. 14-17
@pytest.mark.parametrize("cls", [RGCACLoss, GoalConditionedTD3Loss])
def test_critic_loss_is_clipped_double_q_on_the_smoothed_target_action(cls):
    """Eq. 16: a' = clip(pi'(s'||g) + clip(c nu, -nc, nc), low, high); Eq. 15:
    y = r + gamma (1 - terminated) min_z Q'_z(s', a', g); Eq. 14: sum_z mean_b (Q_z - y)^2."""
    loss, norm = make_loss(cls)
    td = hand_batch()
    torch.manual_seed(11)
    nu = torch.randn(B, 2)                 # the loss's first draw: randn_like(action)
    torch.manual_seed(11)
    got, meta = loss.value_loss(td.clone())

    with torch.no_grad():
        eps = (POLICY_NOISE * nu).clamp(-NOISE_CLIP, NOISE_CLIP)
        s1, g1 = td["next", "observation"], td["next", "desired_goal"]
        raw = pi(loss.target_actor_network_params, norm, s1, g1) + eps
        a1 = torch.maximum(torch.minimum(raw, HIGH), LOW)
        tq = [q(loss.target_qvalue_network_params, z, norm, s1, g1, a1) for z in (0, 1)]
        not_done = 1.0 - td["next", "terminated"].squeeze(-1).float()
        y = td["next", "reward"].squeeze(-1) + GAMMA * not_done * torch.minimum(*tq)
        cur = [q(loss.qvalue_network_params, z, norm, td["observation"], td["desired_goal"],
                 td["action"]) for z in (0, 1)]
        expected = ((cur[0] - y) ** 2 + (cur[1] - y) ** 2).mean()
    # the batch exercises every branch: clipped noise, a clipped action, either critic the
    # minimum, a terminal sample
    assert ((POLICY_NOISE * nu).abs() > NOISE_CLIP).any() and (eps.abs() < NOISE_CLIP).any()
    assert ((raw > HIGH) | (raw < LOW)).any()
    assert (tq[0] < tq[1]).any() and (tq[1] < tq[0]).any()
    torch.testing.assert_close(meta["target_value"], y, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(meta["next_state_value"], torch.minimum(*tq), rtol=1e-5,
                               atol=1e-6)
    torch.testing.assert_close(meta["pred_value"], torch.stack(cur), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    # forward writes each sample's priority: the larger of the twin squared TD errors
    torch.manual_seed(11)
    out_td = td.clone()
    loss(out_td)
    torch.testing.assert_close(out_td["td_error"],
                               torch.maximum((cur[0] - y) ** 2, (cur[1] - y) ** 2),
                               rtol=1e-5, atol=1e-6)
    assert "observation_perturbed" in loss.in_keys or cls is not RGCACLoss
    # the target is a constant: the gradient reaches the critics only, never the targets
    got.backward()
    assert all(p.grad is None for p in loss.actor_network_params.values(True, True))
    assert all(p.grad is not None and p.grad.abs().sum() > 0
               for p in leaves(loss.qvalue_network_params))


# ------------------------------------------------------------------ Eq. 24-25 and Eq. 4
def expected_actor_loss(loss, norm, td, lam, actor=None):
    """-J_a: mean_b [ -(Q_1 + Q_2)(s, pi(s||g), g) / 2 + lam ||pi(s||g) - pi(s~||g)||_2 ],
    critics detached; the actor parameters are the loss's own tensors (gradients flow), or
    ``actor``."""
    actor = loss.actor_network_params if actor is None else actor
    s, g, s_t = td["observation"], td["desired_goal"], td["observation_perturbed"]
    a = pi(actor, norm, s, g)
    a_t = pi(actor, norm, s_t, g)
    f = ((a - a_t) ** 2).sum(-1).sqrt()                                           # Eq. 4
    critics = loss.qvalue_network_params.detach()
    q_mean = (q(critics, 0, norm, s, g, a) + q(critics, 1, norm, s, g, a)) / 2     # Eq. 24
    return (-q_mean + lam * f).mean(), f, q_mean


def test_actor_loss_is_the_twin_mean_plus_lambda_f_with_detached_critics():
    loss, norm = make_loss(lambda_init=0.7)
    td = hand_batch()
    got, meta = loss.actor_loss(td.clone())
    expected, f, q_mean = expected_actor_loss(loss, norm, td, 0.7)
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(meta["f"], f.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(meta["state_action_value_actor"].mean(0), q_mean.detach(),
                               rtol=1e-5, atol=1e-6)
    # the two critics really differ here, and f matters: Q_1 alone or lambda = 0 is far off
    q1 = q(loss.qvalue_network_params, 0, norm, td["observation"], td["desired_goal"],
           pi(loss.actor_network_params, norm, td["observation"], td["desired_goal"]))
    assert (q1 - q_mean).abs().mean() > 1e-2 and float(0.7 * f.mean()) > 1e-2
    # the gradient reaches the actor through both actions, and nothing else
    actor = leaves(loss.actor_network_params)
    grads = torch.autograd.grad(got, actor + leaves(loss.qvalue_network_params) +
                                [loss.log_lambda], allow_unused=True)
    want = torch.autograd.grad(expected, actor)
    for g_got, g_want in zip(grads, want):
        torch.testing.assert_close(g_got, g_want, rtol=1e-4, atol=1e-6)
    assert all(gr is None for gr in grads[len(actor):])


def test_forward_reports_the_same_terms_and_the_batch_f():
    loss, norm = make_loss(lambda_init=0.7)
    td = hand_batch()
    torch.manual_seed(3)
    out = loss(td.clone())
    expected, f, _ = expected_actor_loss(loss, norm, td, 0.7)
    torch.testing.assert_close(out["loss_actor"], expected.detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["f_mean"], f.mean().detach(), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(out["loss_lambda"],
                               (math.log(0.7) * (BETA - f.mean())).detach(), rtol=1e-5,
                               atol=1e-6)
    assert float(out["lambda"]) == pytest.approx(0.7)


def test_policy_divergence_is_eq4_on_a_linear_policy():
    """f = ||pi(s||g) - pi(s~||g)||_2 with pi(s||g) = W s + V g: f = ||W (s~ - s)||_2."""
    W = torch.tensor([[1.0, 0.0, 2.0, 0.0], [0.0, -1.0, 0.0, 3.0]])
    V = torch.tensor([[0.5, 0.5, 0.5], [1.0, -1.0, 0.0]])
    policy = TensorDictModule(lambda s, g: s @ W.T + g @ V.T,
                              in_keys=["observation", "desired_goal"], out_keys=["action"])
    td = TensorDict(observation=torch.tensor([[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0]]),
                    desired_goal=torch.tensor([[1.0, 1.0, 1.0], [2.0, 0.0, -1.0]]),
                    batch_size=[2])
    shift = torch.tensor([[0.1, 0.0, 0.0, 0.0], [0.0, 0.2, 0.1, 0.1]])
    # row 0: W shift = (0.1, 0) -> 0.1; row 1: W shift = (0.2, -0.2 + 0.3) -> sqrt(0.05)
    f = PolicyDivergence(policy)(td, {"observation": td["observation"] + shift})
    torch.testing.assert_close(f, torch.tensor([0.1, math.sqrt(0.05)]))


# ------------------------------------------------------------------ Eq. 26
def test_dual_step_has_the_sign_and_size_of_eq26():
    """loss_lambda = log_lambda (beta - mean f), f detached: one SGD step of rate eta moves
    log_lambda by eta (mean f - beta): up when f exceeds beta, down otherwise."""
    loss, _ = make_loss(lambda_init=2.0)
    opt = torch.optim.SGD([loss.log_lambda], lr=0.5)
    for f, change in (([0.3, 0.5], 0.5 * (0.4 - BETA)), ([0.02, 0.04], 0.5 * (0.03 - BETA))):
        before = float(loss.log_lambda)
        f = torch.tensor(f, requires_grad=True)
        value, meta = loss.lambda_loss_from_f(f)
        assert float(value) == pytest.approx(before * (BETA - float(f.mean())))
        assert float(meta["f_mean"]) == pytest.approx(float(f.mean()))
        opt.zero_grad()
        value.backward()
        assert f.grad is None                                       # f is detached
        opt.step()
        assert float(loss.log_lambda) == pytest.approx(before + change, abs=1e-6)
    assert float(loss.lambda_) == pytest.approx(2.0 * math.exp(0.15 - 0.035), rel=1e-5)


def test_lambda_is_clamped_to_its_bounds():
    loss, _ = make_loss(lambda_init=1.0, lambda_min=0.01, lambda_max=5.0)
    with torch.no_grad():
        loss.log_lambda.fill_(50.0)
    assert float(loss.lambda_) == pytest.approx(5.0)
    assert float(loss.log_lambda) == pytest.approx(math.log(5.0))      # clamped in place
    with torch.no_grad():
        loss.log_lambda.fill_(-50.0)
    assert float(loss.lambda_) == pytest.approx(0.01)
    with torch.no_grad():
        loss.log_lambda.fill_(math.log(0.3))
    assert float(loss.lambda_) == pytest.approx(0.3)                   # inside: unchanged


def test_stepper_does_critic_then_actor_then_dual_with_the_actor_steps_f():
    """Algorithm 2 with plain SGD: step 1 moves only the critics; step 2 moves the critics,
    then the actor by -lr grad(-J_a) at lambda before the dual step, then log_lambda by
    lr (mean f - beta) with f of the actor before its step."""
    loss, norm = make_loss(lambda_init=0.5)
    lr = {"actor": 0.05, "critic": 0.05, "lambda": 0.5}
    stepper = RGCACOptimizationStepper(
        torch.optim.SGD(leaves(loss.actor_network_params), lr=lr["actor"]),
        torch.optim.SGD(leaves(loss.qvalue_network_params), lr=lr["critic"]),
        torch.optim.SGD([loss.log_lambda], lr=lr["lambda"]), policy_update_delay=2)

    class _Trainer:
        loss_module, clip_norm, clip_grad_norm, replay_buffer = loss, None, True, None

        @staticmethod
        def compute_loss(td, method):
            return getattr(loss, method)(td)
    td = hand_batch()
    td["observation_perturbed"] = td["observation"] + 5 * (td["observation_perturbed"] -
                                                           td["observation"])
    actor0 = [p.detach().clone() for p in leaves(loss.actor_network_params)]
    stepper.step(_Trainer, td.clone())
    assert all(torch.equal(p, p0) for p, p0 in zip(leaves(loss.actor_network_params), actor0))
    assert float(loss.lambda_) == pytest.approx(0.5)

    keys = [k for k, p in loss.actor_network_params.items(True, True) if p.requires_grad]
    before = loss.actor_network_params.detach().clone()
    for k in keys:
        before[k].requires_grad_(True)
    out = stepper.step(_Trainer, td.clone())
    # the actor step reads the critics after this step's critic update (they stay put since)
    expected, f, _ = expected_actor_loss(loss, norm, td, 0.5, actor=before)
    grads = torch.autograd.grad(expected, [before[k] for k in keys])
    for k, grad in zip(keys, grads):
        torch.testing.assert_close(loss.actor_network_params[k].detach(),
                                   before[k].detach() - lr["actor"] * grad, rtol=1e-5,
                                   atol=1e-6, msg=str(k))
    f_mean = float(f.mean())
    assert f_mean > BETA                                                   # lambda must rise
    assert float(loss.log_lambda) == pytest.approx(math.log(0.5) + lr["lambda"] *
                                                   (f_mean - BETA), abs=1e-6)
    assert float(out["f_mean"]) == pytest.approx(f_mean, rel=1e-5)


# ------------------------------------------------------------------ Eq. 2 budgets
DM, DA = 0.2, 0.05


def test_budgets_are_one_l1_ball_per_part():
    """||Delta^m - 1||_1 <= delta^m and ||Delta^a||_1 <= delta^a, on their own blocks of the
    flat deviation [Delta^m - 1, Delta^a]; s~ = Delta^m s + Delta^a."""
    P = PerturbationSet(delta_m=DM, delta_a=DA)
    delta = torch.tensor([
        [0.1, -0.1, 0.0, 0.02, 0.0, -0.03],     # |m| = 0.2, |a| = 0.05: on both boundaries
        [0.1, -0.1, 0.01, 0.0, 0.0, 0.0],       # |m| = 0.21 > delta^m
        [0.0, 0.0, 0.0, 0.03, 0.03, 0.0],       # |a| = 0.06 > delta^a
        [0.0, 0.0, 0.0, 0.1, 0.0, 0.0],         # |a| = 0.1: inside delta^m, outside delta^a
        [0.0, 0.04, 0.0, 0.0, 0.0, 0.0],        # |m| = 0.04: inside both
    ])
    assert P.is_feasible(delta, (3,)).tolist() == [True, False, False, False, True]
    torch.testing.assert_close(P.norms(delta, (3,)), torch.tensor(
        [[0.2, 0.05], [0.21, 0.0], [0.0, 0.06], [0.0, 0.1], [0.04, 0.0]]))
    s = torch.tensor([[1.0, -2.0, 3.0]]).expand(5, 3)
    s_t = P.apply({"observation": s}, delta, (3,))["observation"]
    torch.testing.assert_close(s_t[0], torch.tensor([1.1 + 0.02, -1.8, 3.0 - 0.03]))
    torch.testing.assert_close(s_t[3], torch.tensor([1.1, -2.0, 3.0]))
    torch.testing.assert_close(s_t[4], torch.tensor([1.0, -2.08, 3.0]))
    # projection, by hand: m = (0.3, 0.1, 0) onto radius 0.2 -> theta 0.1 -> (0.2, 0, 0);
    # a = (0.04, -0.04, 0) onto 0.05 -> theta 0.015 -> (0.025, -0.025, 0)
    proj = P.project(torch.tensor([[0.3, 0.1, 0.0, 0.04, -0.04, 0.0]]), (3,))
    torch.testing.assert_close(proj, torch.tensor([[0.2, 0.0, 0.0, 0.025, -0.025, 0.0]]))


@pytest.mark.parametrize("name", ["whitebox", "blackbox", "mixed", "vertex", "random"])
def test_every_attack_spends_at_most_each_budget_on_its_own_block(name):
    """Norms and s~ recomputed here from the attack's Delta: the m-block within delta^m, the
    a-block within delta^a (distinct budgets, so swapping them shows), s~ = (1 + dm) s + da."""
    W = torch.randn(2, OBS + GOAL, generator=torch.Generator().manual_seed(4))
    policy = TensorDictModule(lambda s, g: torch.tanh(torch.cat([s, g], -1) @ W.T),
                              in_keys=["observation", "desired_goal"], out_keys=["action"])
    kw = dict(omega=0.5, draw="sample", whitebox={"steps": 2},
              blackbox={"iterations": 3, "n_candidates": 8}) if name == "mixed" else \
        dict(iterations=3, n_candidates=8) if name == "blackbox" else \
        dict(steps=2) if name == "whitebox" else {}
    attack = make_attack(name, policy, seed=0, delta_m=DM, delta_a=DA, **kw)
    td = hand_batch().select("observation", "desired_goal")
    td["observation"] = td["observation"] * 3
    s_t = attack.perturb(td)["observation"]
    d = attack.last_delta
    m, a = d[:, :OBS], d[:, OBS:]
    assert (m.abs().sum(-1) <= DM * (1 + 1e-5)).all() and (a.abs().sum(-1) <= DA * (1 + 1e-5)).all()
    assert (m.abs().sum(-1) > DA * 1.5).any()          # it uses the larger budget where it has it
    torch.testing.assert_close(s_t, (1 + m) * td["observation"] + a)


class _ModeLinear(torch.nn.Module):
    """pi(s||g) = W s + V g when deterministic, 3 (W s + V g) otherwise (so the mode shows)."""

    W = torch.tensor([[1.0, 0.0, 2.0, 0.0], [0.0, -1.0, 0.0, 3.0]])
    V = torch.tensor([[0.5, 0.5, 0.5], [1.0, -1.0, 0.0]])

    def forward(self, s, g):
        from torchrl.envs.utils import ExplorationType, exploration_type
        a = s @ self.W.T + g @ self.V.T
        return a if exploration_type() == ExplorationType.DETERMINISTIC else 3 * a


def _policies():
    """The same pi as a plain module (called on its tensors), as a two-module sequence and as
    a module with a second output (both called on a tensordict)."""
    from tensordict.nn import TensorDictSequential
    net = _ModeLinear()
    plain = TensorDictModule(net, in_keys=["observation", "desired_goal"], out_keys=["action"])
    seq = TensorDictSequential(
        TensorDictModule(net, in_keys=["observation", "desired_goal"], out_keys=["pre"]),
        TensorDictModule(lambda x: x * 1.0, in_keys=["pre"], out_keys=["action"]))
    two = TensorDictModule(lambda s, g: (net(s, g), s.sum(-1, keepdim=True)),
                           in_keys=["observation", "desired_goal"], out_keys=["action", "extra"])
    return {"plain": plain, "sequence": seq, "two_outputs": two}


@pytest.mark.parametrize("kind", ["plain", "sequence", "two_outputs"])
def test_policy_divergence_is_eq4_for_any_tensordict_policy_in_its_mode(kind):
    from torchrl.envs.utils import ExplorationType
    td = TensorDict(observation=torch.tensor([[1.0, 2.0, 3.0, 4.0], [0.0, 0.0, 0.0, 0.0]]),
                    desired_goal=torch.tensor([[1.0, 1.0, 1.0], [2.0, 0.0, -1.0]]),
                    batch_size=[2])
    before = td.clone()
    shift = torch.tensor([[0.1, 0.0, 0.0, 0.0], [0.0, 0.2, 0.1, 0.1]])
    perturbed = {"observation": td["observation"] + shift}
    want = torch.tensor([0.1, math.sqrt(0.05)])
    f = PolicyDivergence(_policies()[kind])
    torch.testing.assert_close(f(td, perturbed), want)                 # deterministic default
    assert f.n_policy_calls == 2                                        # clean and perturbed
    torch.testing.assert_close(f.action(td), td["observation"] @ _ModeLinear.W.T
                               + td["desired_goal"] @ _ModeLinear.V.T)
    assert f.n_policy_calls == 3
    assert (td == before).all()                                         # the input is not written
    noisy = PolicyDivergence(_policies()[kind], exploration_type=ExplorationType.RANDOM)
    torch.testing.assert_close(noisy(td, perturbed), 3 * want)


def test_policy_divergence_calls_a_plain_module_on_its_tensors():
    """A plain TensorDictModule writing only the action is called on its tensors (no
    tensordict built per call: its TensorDictModule-level hooks never fire); any other
    policy goes through its tensordict."""
    td = TensorDict(observation=torch.ones(2, 4), desired_goal=torch.ones(2, 3), batch_size=[2])
    for kind, through_tensordict in (("plain", 0), ("sequence", 2), ("two_outputs", 2)):
        policy, calls = _policies()[kind], []
        policy.register_forward_pre_hook(lambda *args: calls.append(1))
        PolicyDivergence(policy)(td, {"observation": td["observation"] + 0.1})
        assert len(calls) == through_tensordict, kind


# ------------------------------------------------------------------ the goal reward
def test_goal_reward_and_success_at_and_around_the_threshold():
    """panda-gym's definitions: reward = -(d > threshold) (sparse) or -d (dense), success =
    d < threshold, d the L2 distance over the last dim, for any batch shape; default 0.05."""
    from rgcrl_trl.envs import GoalReward
    goal = torch.zeros(2, 4, 3)
    achieved = torch.zeros(2, 4, 3)
    achieved[..., 0] = torch.tensor([0.0, 0.04, 0.05, 0.06])       # d per step of 4
    achieved[1, :, 1] = 0.0
    sparse, dense = GoalReward(), GoalReward(0.05, "dense")
    want = torch.tensor([0.0, 0.0, 0.0, -1.0]).expand(2, 4).unsqueeze(-1)
    torch.testing.assert_close(sparse(achieved, goal), want)       # at d == 0.05: reward 0
    assert sparse.is_success(achieved, goal).squeeze(-1).tolist() == [[True, True, False, False]] * 2
    torch.testing.assert_close(dense(achieved, goal), -achieved[..., :1])
    # the distance runs over the goal's coordinates, not over another dim
    achieved[0, 0] = torch.tensor([0.03, 0.04, 0.0])               # d = 0.05
    torch.testing.assert_close(sparse.distance(achieved, goal)[0, 0], torch.tensor([0.05]))
    for bad in (0.0, -0.1):
        with pytest.raises(ValueError, match="distance_threshold must be > 0"):
            GoalReward(bad)
    with pytest.raises(ValueError, match="reward_type"):
        GoalReward(0.05, "shaped")


def test_budgets_of_two_keys_of_different_sizes():
    """keys=[observation (3), extra (2)]: four blocks [m_obs, a_obs, m_extra, a_extra], each its
    own ball (the budgets apply per key)."""
    P = PerturbationSet(delta_m=DM, delta_a=DA, keys=["observation", "extra"])
    dims = (3, 2)
    assert repr(P) == "PerturbationSet(delta_m=0.2, delta_a=0.05, keys=['observation', 'extra'])"
    assert P.size(dims) == 10
    torch.testing.assert_close(P.block_sum(torch.ones(1, 10), dims),
                               torch.tensor([[3.0, 3.0, 2.0, 2.0]]))
    torch.testing.assert_close(P.block_expand(torch.tensor([[1.0, 2.0, 3.0, 4.0]]), dims),
                               torch.tensor([[1.0, 1, 1, 2, 2, 2, 3, 3, 4, 4]]))
    r = P.radius_vector(dims, dtype=torch.float64)
    assert r.dtype == torch.float64
    torch.testing.assert_close(r, torch.tensor([DM] * 3 + [DA] * 3 + [DM] * 2 + [DA] * 2,
                                               dtype=torch.float64))
    radii = P.radii(dims, dtype=torch.float64)
    assert radii.dtype == torch.float64 and radii.tolist() == [DM, DA, DM, DA]
    delta = torch.tensor([
        [0.1, 0.0, 0.0, 0.0, 0.0, 0.05, 0.2, 0.0, 0.0, 0.0],    # every block inside
        [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.15, 0.1, 0.0, 0.0],    # m_extra = 0.25 > 0.2
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.03, -0.03],  # a_extra = 0.06 > 0.05
    ])
    torch.testing.assert_close(P.norms(delta, dims), torch.tensor(
        [[0.1, 0.05, 0.2, 0.0], [0.1, 0.0, 0.25, 0.0], [0.0, 0.0, 0.0, 0.06]]))
    assert P.is_feasible(delta, dims).tolist() == [True, False, False]
    obs = {"observation": torch.tensor([[1.0, 2.0, 3.0]]).expand(3, 3),
           "extra": torch.tensor([[10.0, -10.0]]).expand(3, 2)}
    out = P.apply(obs, delta, dims)
    torch.testing.assert_close(out["observation"][0], torch.tensor([1.1, 2.0, 3.05]))
    torch.testing.assert_close(out["extra"][1], torch.tensor([11.5, -11.0]))
    proj = P.project(delta[1:2], dims)                    # only m_extra moves: (0.15, 0.1) -> 0.2
    torch.testing.assert_close(proj, torch.tensor([[0.1, 0, 0, 0, 0, 0, 0.125, 0.075, 0, 0]]))


def test_vertex_oracle_puts_each_budget_on_its_largest_gradient_coordinate():
    """argmax over the set of <grad, delta>: per block, +-radius on the coordinate of largest
    |grad| with its sign; a zero-radius block stays 0 and does not stop the later blocks."""
    P = PerturbationSet(delta_m=0.0, delta_a=1.0)
    grad = torch.tensor([[0.1, -0.5, 0.2, 0.3, -0.9, 0.0],
                         [2.0, 0.0, 0.0, 0.0, 0.0, 0.4]], dtype=torch.float64)
    out = P.vertex_oracle(grad, (3,))
    assert out.dtype == torch.float64
    torch.testing.assert_close(out, torch.tensor([[0.0, 0, 0, 0, -1.0, 0],
                                                  [0.0, 0, 0, 0, 0, 1.0]], dtype=torch.float64))


@pytest.mark.parametrize("action_l2", [0.0, 1.0])
def test_td3_actor_loss_is_minus_q1_plus_the_action_penalty(action_l2):
    """TD3's actor: mean_b [ -Q_1(s, pi(s||g), g) + action_l2 mean_i (pi_i / high_i)^2 ],
    critics detached; only Q_1 is reported."""
    loss, norm = make_loss(GoalConditionedTD3Loss, action_l2=action_l2)
    td = hand_batch()
    got, meta = loss.actor_loss(td.clone())
    a = pi(loss.actor_network_params, norm, td["observation"], td["desired_goal"])
    q1 = q(loss.qvalue_network_params.detach(), 0, norm, td["observation"], td["desired_goal"], a)
    expected = (-q1 + action_l2 * ((a / HIGH) ** 2).mean(-1)).mean()
    torch.testing.assert_close(got, expected, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(meta["state_action_value_actor"], q1.detach()[None],
                               rtol=1e-5, atol=1e-6)
    grads = torch.autograd.grad(got, leaves(loss.qvalue_network_params), allow_unused=True)
    assert all(g is None for g in grads)


def test_next_key_prefixes_plain_and_nested_keys():
    from rgcrl_trl.objectives.td3 import next_key
    assert next_key("reward") == ("next", "reward")
    assert next_key(("agent", "reward")) == ("next", "agent", "reward")


@pytest.mark.parametrize("by_norm", [True, False])
def test_stepper_clips_the_critic_and_actor_gradients_but_not_the_dual_step(by_norm):
    """The trainer's clip_norm: the SGD steps of critic and actor move their parameters by
    lr * clip (by norm: the whole step's L2 norm; by value: no coordinate more than that);
    the dual step is not clipped: log_lambda still moves by lr (mean f - beta)."""
    loss, norm = make_loss(lambda_init=0.5)
    td = hand_batch()
    td["observation_perturbed"] = td["observation"] + 5 * (td["observation_perturbed"] -
                                                           td["observation"])
    clip, lr = 1e-3, 0.1
    stepper = RGCACOptimizationStepper(
        torch.optim.SGD(leaves(loss.actor_network_params), lr=lr),
        torch.optim.SGD(leaves(loss.qvalue_network_params), lr=lr),
        torch.optim.SGD([loss.log_lambda], lr=lr), policy_update_delay=1)

    class _Trainer:
        loss_module, clip_norm, clip_grad_norm, replay_buffer = loss, clip, by_norm, None

        @staticmethod
        def compute_loss(td, method):
            return getattr(loss, method)(td)
    _, f, _ = expected_actor_loss(loss, norm, td, 0.5)
    before = {name: [p.detach().clone() for p in leaves(getattr(loss, name))]
              for name in ("actor_network_params", "qvalue_network_params")}
    stepper.step(_Trainer, td.clone())
    for name, old in before.items():
        step = torch.cat([(p.detach() - p0).reshape(-1)
                          for p, p0 in zip(leaves(getattr(loss, name)), old)])
        if by_norm:
            assert float(step.norm()) == pytest.approx(lr * clip, rel=1e-3), name
        else:
            assert float(step.abs().max()) == pytest.approx(lr * clip, rel=1e-3), name
    assert float(loss.log_lambda) == pytest.approx(
        math.log(0.5) + lr * (float(f.mean()) - BETA), abs=1e-6)


def test_stepper_defaults_delay_the_actor_by_two_and_clear_the_gradients():
    loss, _ = make_loss()
    opts = [torch.optim.SGD(leaves(loss.actor_network_params), lr=0.1),
            torch.optim.SGD(leaves(loss.qvalue_network_params), lr=0.1),
            torch.optim.SGD([loss.log_lambda], lr=0.1)]
    stepper = RGCACOptimizationStepper(*opts)

    class _Trainer:
        loss_module, clip_norm, clip_grad_norm, replay_buffer = loss, None, True, None

        @staticmethod
        def compute_loss(td, method):
            return getattr(loss, method)(td)
    actor0 = [p.detach().clone() for p in leaves(loss.actor_network_params)]
    moved = []
    for _ in range(4):
        stepper.step(_Trainer, hand_batch())
        moved.append(not all(torch.equal(p, p0) for p, p0 in
                             zip(leaves(loss.actor_network_params), actor0)))
        actor0 = [p.detach().clone() for p in leaves(loss.actor_network_params)]
        assert all(p.grad is None for p in leaves(loss.qvalue_network_params))
        assert all(p.grad is None for p in leaves(loss.actor_network_params))
        assert loss.log_lambda.grad is None
    assert moved == [False, True, False, True]


def _trainer(loss, clip_norm=None, replay_buffer=None):
    class _Trainer:
        loss_module, clip_grad_norm = loss, True

        @staticmethod
        def compute_loss(td, method):
            return getattr(loss, method)(td)
    _Trainer.clip_norm, _Trainer.replay_buffer = clip_norm, replay_buffer
    return _Trainer


def _adam_stepper(loss):
    return RGCACOptimizationStepper(
        torch.optim.Adam(leaves(loss.actor_network_params), lr=0.01),
        torch.optim.Adam(leaves(loss.qvalue_network_params), lr=0.01),
        torch.optim.Adam([loss.log_lambda], lr=0.1))


def test_stepper_resumes_from_its_state_dict():
    """A stepper loaded from another's state_dict (its step count and all three Adam states,
    the dual one included) takes the same next actor and dual step as the original."""
    loss, _ = make_loss(lambda_init=0.5)
    stepper = _adam_stepper(loss)
    for seed in range(3):                                   # critic, actor + dual, critic
        torch.manual_seed(seed)
        stepper.step(_trainer(loss), hand_batch(seed))
    resumed_loss, _ = make_loss(lambda_init=0.5)
    resumed_loss.load_state_dict(loss.state_dict())
    resumed = _adam_stepper(resumed_loss)
    # a copy, as a checkpoint file gives: the optimisers' state_dicts hold their live tensors
    resumed.load_state_dict(copy.deepcopy(stepper.state_dict()))
    assert resumed.optimizer_lambda.state_dict()["state"][0]["step"] == 1
    for run_loss, run in ((loss, stepper), (resumed_loss, resumed)):
        torch.manual_seed(7)
        run.step(_trainer(run_loss), hand_batch(7))          # step 4: actor and dual
    assert float(resumed_loss.log_lambda) == pytest.approx(float(loss.log_lambda), abs=1e-6)
    assert resumed.optimizer_lambda.state_dict()["state"][0]["step"] == 2
    for k, p in loss.actor_network_params.items(True, True):
        torch.testing.assert_close(resumed_loss.actor_network_params[k], p, msg=str(k))


def test_stepper_writes_the_twin_max_squared_td_error_as_the_priority():
    """With a prioritised buffer, each step hands the batch back with priority
    max_z (Q_z(s, a, g) - y)^2, at the critics before the step (Eq. 15's y); a buffer
    without priorities is left alone."""
    loss, norm = make_loss()
    td = hand_batch()
    with torch.no_grad():
        torch.manual_seed(11)
        nu = torch.randn(B, 2)
        eps = (POLICY_NOISE * nu).clamp(-NOISE_CLIP, NOISE_CLIP)
        s1, g1 = td["next", "observation"], td["next", "desired_goal"]
        a1 = torch.maximum(torch.minimum(pi(loss.target_actor_network_params, norm, s1, g1)
                                         + eps, HIGH), LOW)
        y = td["next", "reward"].squeeze(-1) + GAMMA * (
            1.0 - td["next", "terminated"].squeeze(-1).float()) * torch.minimum(
            *[q(loss.target_qvalue_network_params, z, norm, s1, g1, a1) for z in (0, 1)])
        cur = [q(loss.qvalue_network_params, z, norm, td["observation"], td["desired_goal"],
                 td["action"]) for z in (0, 1)]
        want = torch.maximum((cur[0] - y) ** 2, (cur[1] - y) ** 2)

    class _Prioritised:
        seen = []

        def update_tensordict_priority(self, batch):
            self.seen.append(batch["td_error"].clone())
    buffer = _Prioritised()
    torch.manual_seed(11)
    _adam_stepper(loss).step(_trainer(loss, replay_buffer=buffer), td.clone())
    assert len(buffer.seen) == 1
    torch.testing.assert_close(buffer.seen[0], want, rtol=1e-5, atol=1e-6)
    plain = td.clone()
    torch.manual_seed(11)
    _adam_stepper(loss).step(_trainer(loss, replay_buffer=object()), plain)
    assert "td_error" not in plain.keys()


def test_td3_value_loss_with_another_estimator_is_torchrls():
    """A value estimator other than TD(0) takes TorchRL's own TD3Loss.value_loss: the same
    loss and target as torchrl's TD3Loss on the same parameters and noise."""
    from torchrl.objectives import TD3Loss, ValueEstimators
    loss, _ = make_loss(GoalConditionedTD3Loss)
    ref = TD3Loss(loss.actor_network, loss.qvalue_network,
                  action_spec=_SpecEnv.full_action_spec["action"], num_qvalue_nets=2,
                  policy_noise=POLICY_NOISE, noise_clip=NOISE_CLIP, loss_function="l2")
    ref.load_state_dict(loss.state_dict())
    for module in (loss, ref):
        module.make_value_estimator(ValueEstimators.TD1, gamma=GAMMA)
    td = hand_batch()
    torch.manual_seed(11)
    got, meta = loss.value_loss(td.clone())
    torch.manual_seed(11)
    want, want_meta = ref.value_loss(td.clone())
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(meta["target_value"], want_meta["target_value"])


def test_td3_loss_moved_to_float64_reads_its_new_weights():
    """.double() replaces the parameter tensors: the loss then computes in float64 on them
    (the same critic loss as in float32, to float32 precision)."""
    loss, _ = make_loss(GoalConditionedTD3Loss)
    td = hand_batch()
    torch.manual_seed(11)
    single, _ = loss.value_loss(td.clone())
    loss.double()
    torch.manual_seed(11)
    double, meta = loss.value_loss(td.apply(lambda x: x.double() if x.is_floating_point() else x))
    assert double.dtype == meta["pred_value"].dtype == torch.float64
    torch.testing.assert_close(double.float(), single, rtol=1e-4, atol=1e-5)


def test_stepper_keeps_zeroed_gradients_when_asked():
    """``zero_grad_set_to_none=False`` reaches the optimisers: zeroed, not cleared."""
    loss, _ = make_loss()
    opts = [torch.optim.SGD(leaves(loss.actor_network_params), lr=0.1),
            torch.optim.SGD(leaves(loss.qvalue_network_params), lr=0.1),
            torch.optim.SGD([loss.log_lambda], lr=0.1)]
    stepper = RGCACOptimizationStepper(*opts, zero_grad_set_to_none=False)
    for _ in range(2):
        stepper.step(_trainer(loss), hand_batch())
    for p in [*leaves(loss.qvalue_network_params), *leaves(loss.actor_network_params),
              loss.log_lambda]:
        assert p.grad is not None and not p.grad.any()
