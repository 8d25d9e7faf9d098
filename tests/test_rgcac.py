import copy
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.objectives import SoftUpdate, TD3Loss

from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic
from rgcrl_trl.objectives.rgcac import RGCACLoss, RGCACOptimizationStepper

B = 64


@pytest.fixture(scope="module")
def env():
    return make_env("Push", seed=0)


def batch(env, perturb=0.05, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs_dim = env.observation_spec["observation"].shape[-1]
    obs = torch.randn(B, obs_dim, generator=g)
    td = TensorDict({
        "observation": obs, "desired_goal": torch.randn(B, 3, generator=g),
        "action": torch.rand(B, 3, generator=g) * 2 - 1,
        "observation_perturbed": obs + perturb * torch.randn(B, obs_dim, generator=g),
        "next": {"observation": torch.randn(B, obs_dim, generator=g),
                 "desired_goal": torch.randn(B, 3, generator=g),
                 "reward": -torch.ones(B, 1), "done": torch.zeros(B, 1, dtype=torch.bool),
                 "terminated": torch.zeros(B, 1, dtype=torch.bool)},
    }, [B])
    return td


def make_loss(env, **kw):
    torch.manual_seed(0)
    actor, critic, _ = make_actor_critic(env, normalize=False)
    loss = RGCACLoss(actor, critic, action_spec=env.full_action_spec["action"], **kw)
    loss.make_value_estimator(gamma=0.98)
    return loss


def test_keys_and_shapes(env):
    out = make_loss(env)(batch(env))
    for key in ["loss_qvalue", "loss_actor", "loss_lambda", "lambda", "f_mean",
                "state_action_value_actor", "pred_value", "target_value"]:
        assert out[key].shape == (), key
    assert out["f_mean"] > 0
    assert not out["lambda"].requires_grad and not out["f_mean"].requires_grad


def _lambda_after_steps(env, perturb, steps=20, beta=0.1):
    loss = make_loss(env, beta=beta)
    opt = torch.optim.Adam([loss.log_lambda], lr=0.05)
    td = batch(env, perturb)
    start = loss.lambda_.item()
    for _ in range(steps):
        l, meta = loss.lambda_loss(td)
        opt.zero_grad()
        l.backward()
        opt.step()
    return start, loss.lambda_.item(), meta["f_mean"].item()


def test_lambda_rises_when_f_exceeds_beta(env):
    start, end, f = _lambda_after_steps(env, perturb=5.0)
    assert f > 0.1 and end > start


@pytest.mark.slow
def test_lambda_falls_when_f_below_beta_and_stays_positive(env):
    start, end, f = _lambda_after_steps(env, perturb=1e-4)
    assert f < 0.1 and end < start
    _, end_long, _ = _lambda_after_steps(env, perturb=0.0, steps=2000)
    assert end_long > 0  # clamped at lambda_min, never negative
    assert end_long == pytest.approx(1e-4, rel=1e-3)


def test_critic_target_equals_td3loss(env):
    ours = make_loss(env)
    td3 = TD3Loss(copy.deepcopy(ours.actor_network), copy.deepcopy(ours.qvalue_network),
                  action_spec=env.full_action_spec["action"], loss_function="l2")
    td3.load_state_dict({k: v for k, v in ours.state_dict().items() if "lambda" not in k})
    td3.make_value_estimator(gamma=0.98)
    td = batch(env, perturb=0.0)
    torch.manual_seed(5)
    l_ours, m_ours = ours.value_loss(td.clone())
    torch.manual_seed(5)
    l_td3, m_td3 = td3.value_loss(td.clone())
    torch.testing.assert_close(m_ours["target_value"], m_td3["target_value"])
    torch.testing.assert_close(l_ours, l_td3)


def test_unperturbed_actor_loss_is_minus_mean_twin_q(env):
    loss = make_loss(env)
    td = batch(env, perturb=0.0)
    l, meta = loss.actor_loss(td)
    assert meta["f"].abs().max() == 0
    torch.testing.assert_close(l, -meta["state_action_value_actor"].mean(0).mean())


def test_robustness_term_sends_gradient_into_actor(env):
    loss = make_loss(env)
    td = batch(env, perturb=0.5)
    _, f = loss.policy_divergence(td)
    params = [p for p in loss.actor_network_params.values(True, True) if p.requires_grad]
    grads = torch.autograd.grad(f.mean(), params, allow_unused=True)
    assert any(g is not None and g.abs().sum() > 0 for g in grads)
    # lambda scales that gradient: the actor loss gradient changes with lambda
    def actor_grad(log_lam):
        loss.log_lambda.data.fill_(log_lam)
        l, _ = loss.actor_loss(td)
        return torch.autograd.grad(l, params[0])[0]
    assert not torch.allclose(actor_grad(-5.0), actor_grad(2.0))
    # and no gradient reaches the critics from the actor loss
    l, _ = loss.actor_loss(td)
    l.backward()
    assert all(p.grad is None for p in loss.qvalue_network_params.values(True, True))


def test_soft_update_leaves_lambda_alone(env):
    loss = make_loss(env)
    before = loss.log_lambda.detach().clone()
    SoftUpdate(loss, tau=0.5).step()
    assert torch.equal(loss.log_lambda.detach(), before)
    assert not any("lambda" in k for k in loss.target_qvalue_network_params.keys(True, True))


def test_set_keys_and_missing_key(env):
    loss = make_loss(env)
    td = batch(env).rename_key_("observation_perturbed", "obs_adv")
    with pytest.raises(KeyError, match="observation_perturbed"):
        loss(td)
    loss.set_keys(perturbed_observation="obs_adv")
    assert torch.isfinite(loss(td)["loss_actor"])


def test_stepper_updates_critic_every_step_actor_and_lambda_every_second(env):
    loss = make_loss(env)
    opt_a = torch.optim.Adam(loss.actor_network_params.values(True, True), lr=1e-3)
    opt_c = torch.optim.Adam(loss.qvalue_network_params.values(True, True), lr=1e-3)
    opt_l = torch.optim.Adam([loss.log_lambda], lr=1e-3)
    stepper = RGCACOptimizationStepper(opt_a, opt_c, opt_l, policy_update_delay=2)

    class _T:   # what the stepper reads from a torchrl Trainer
        loss_module, clip_norm, clip_grad_norm = loss, None, True

        @staticmethod
        def compute_loss(td, method):
            return getattr(loss, method)(td)
    td = batch(env, perturb=5.0)
    actor0 = loss.actor_network_params.clone()
    lam0 = loss.lambda_.item()
    out1 = stepper.step(_T, td)
    assert torch.equal(loss.actor_network_params["module", "mlp", "0", "weight"],
                       actor0["module", "mlp", "0", "weight"])
    assert loss.lambda_.item() == lam0
    out2 = stepper.step(_T, td)
    assert not torch.equal(loss.actor_network_params["module", "mlp", "0", "weight"],
                           actor0["module", "mlp", "0", "weight"])
    assert loss.lambda_.item() > lam0  # f > beta: lambda rises
    assert set(out1.keys()) == set(out2.keys())


def test_bad_arguments(env):
    actor, critic, _ = make_actor_critic(env)
    with pytest.raises(ValueError, match="beta"):
        RGCACLoss(actor, critic, action_spec=env.full_action_spec["action"], beta=-0.1)
    with pytest.raises(ValueError, match="lambda"):
        RGCACLoss(actor, critic, action_spec=env.full_action_spec["action"], lambda_init=0.0)
    with pytest.raises(ValueError, match="robust_goals"):
        RGCACLoss(actor, critic, action_spec=env.full_action_spec["action"],
                  robust_goals="relabelled")


def test_robust_goals_desired_averages_f_over_the_unrelabelled_samples_only(env):
    """robust_goals="desired": the actor loss is -mean Q~ + lambda * mean of f over the
    samples whose goal was not relabelled, the dual step reads that same mean, and a batch
    without the HER flag is refused by name; "all" ignores the flag."""
    td = batch(env)
    td["relabelled"] = torch.arange(B) % 4 != 0                      # a quarter kept their goal
    every = make_loss(env)
    desired = make_loss(env, robust_goals="desired")
    _, f = every.policy_divergence(td)
    loss_all, meta_all = every.actor_loss(td)
    loss_des, meta_des = desired.actor_loss(td)
    torch.testing.assert_close(meta_des["f"], f.detach()[~td["relabelled"]])
    lam = every.lambda_
    q = meta_all["state_action_value_actor"].mean(0)
    torch.testing.assert_close(loss_all, (-q + lam * f).mean())
    torch.testing.assert_close(loss_des, -q.mean() + lam * f[~td["relabelled"]].mean())
    l_des, m_des = desired.lambda_loss(td)
    torch.testing.assert_close(m_des["f_mean"], f.detach()[~td["relabelled"]].mean())
    td["relabelled"] = torch.ones(B, dtype=torch.bool)               # nothing kept: no dual step
    l_none, _ = desired.lambda_loss(td)
    assert float(l_none) == 0.0
    del td["relabelled"]
    with pytest.raises(KeyError, match="relabelled"):
        desired.actor_loss(td)
    every.actor_loss(td)


def test_stepper_attacks_only_the_unrelabelled_rows_with_robust_goals_desired(env):
    """The loss-side attack sees the rows f is read on; the other rows get s~ = s."""
    loss = make_loss(env, robust_goals="desired")
    seen = []

    def attack(td):
        seen.append(td.shape[0])
        td.set("observation_perturbed", td.get("observation") + 1.0)
        return td
    opt = lambda params: torch.optim.Adam(params, lr=1e-3)  # noqa: E731
    stepper = RGCACOptimizationStepper(opt(loss.actor_network_params.values(True, True)),
                                       opt(loss.qvalue_network_params.values(True, True)),
                                       opt([loss.log_lambda]), attack=attack,
                                       policy_update_delay=1)

    class _T:
        loss_module, clip_norm, clip_grad_norm = loss, None, True

        @staticmethod
        def compute_loss(td, method):
            return getattr(loss, method)(td)
    td = batch(env)
    kept = torch.arange(B) % 4 == 0
    td["relabelled"] = ~kept
    stepper.step(_T, td)
    assert seen == [int(kept.sum())]
    torch.testing.assert_close(td["observation_perturbed"][kept], td["observation"][kept] + 1.0)
    torch.testing.assert_close(td["observation_perturbed"][~kept], td["observation"][~kept])


def test_argument_bounds(env):
    """beta = 0 and lambda_min = lambda_init = lambda_max are allowed; lambda_min = 0 is not;
    the default clamp of lambda is [1e-4, 1e4]; an actor reading another observation key than
    the loss's is refused by name."""
    spec = env.full_action_spec["action"]
    actor, critic, _ = make_actor_critic(env)
    assert RGCACLoss(actor, critic, action_spec=spec, beta=0).beta == 0.0
    fixed = RGCACLoss(actor, critic, action_spec=spec, lambda_min=2.0, lambda_init=2.0,
                      lambda_max=2.0)
    assert float(fixed.lambda_) == pytest.approx(2.0)
    with pytest.raises(ValueError, match=r"0 < lambda_min .* got 0.0, 1.0"):
        RGCACLoss(actor, critic, action_spec=spec, lambda_min=0.0)
    default = RGCACLoss(actor, critic, action_spec=spec)
    assert float(default.min_log_lambda) == pytest.approx(math.log(1e-4))
    assert float(default.max_log_lambda) == pytest.approx(math.log(1e4))
    renamed = TensorDictModule(actor.module, in_keys=["obs", "desired_goal"],
                               out_keys=["action"])
    with pytest.raises(ValueError, match="observation key 'observation' is not the actor's "
                                         "first in_key 'obs'"):
        RGCACLoss(renamed, critic, action_spec=spec)


def test_per_sample_actor_loss_is_minus_twin_mean_plus_lambda_f(env):
    """With ``reduction="none"`` the actor loss is Eq. 25 per sample: ``-mean_z Q_z + lambda f``."""
    loss = make_loss(env, reduction="none", lambda_init=0.5)
    td = batch(env, seed=3)
    _, f = loss.policy_divergence(td)
    per_sample, meta = loss.actor_loss(td)
    q = meta["state_action_value_actor"]
    assert q.shape == (2, B) and not torch.allclose(q[0], q[1])
    torch.testing.assert_close(per_sample, -q.mean(0) + 0.5 * f.detach())


def test_robust_goals_desired_with_one_kept_goal_weights_its_f_fully(env):
    td = batch(env, seed=4)
    td["relabelled"] = torch.ones(B, dtype=torch.bool)
    td["relabelled"][7] = False
    loss = make_loss(env, robust_goals="desired")
    _, f = loss.policy_divergence(td)
    value, meta = loss.actor_loss(td)
    q = meta["state_action_value_actor"].mean(0)
    torch.testing.assert_close(value, -q.mean() + loss.lambda_ * f.detach()[7])
