"""The fused TD3 / RGCAC steps give TorchRL's numbers (rgcrl_trl.objectives.fused)."""
import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import SoftUpdate, TD3Loss
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic
from rgcrl_trl.objectives.fused import FusedTD3OptimizationStepper, Unsupported
from rgcrl_trl.objectives.rgcac import RGCACLoss, RGCACOptimizationStepper
from rgcrl_trl.pipeline import trainable

B = 64
STEPS = 6


@pytest.fixture(scope="module")
def env():
    return make_env("PickAndPlace", seed=0)


def batch(env, seed, n=B, terminated_share=0.2):
    g = torch.Generator().manual_seed(seed)
    o = env.observation_spec["observation"].shape[-1]
    r = lambda *s: torch.randn(n, *s, generator=g)  # noqa: E731
    obs = r(o) * 2 + 1
    return TensorDict({
        "observation": obs, "desired_goal": r(3), "action": torch.rand(n, 4, generator=g) * 2 - 1,
        "observation_perturbed": obs + 0.05 * r(o),
        "next": {"observation": r(o) * 2 + 1, "desired_goal": r(3),
                 "reward": -(torch.rand(n, 1, generator=g) < 0.7).float(),
                 "done": torch.zeros(n, 1, dtype=torch.bool),
                 "terminated": torch.rand(n, 1, generator=g) < terminated_share},
    }, [n])


class _Trainer:
    """What the steppers read from a torchrl Trainer."""
    clip_grad_norm, clip_norm, replay_buffer = True, None, None

    def __init__(self, loss):
        self.loss_module = loss

    def compute_loss(self, td, method=None):
        return self.loss_module(td) if method is None else getattr(self.loss_module, method)(td)


def agent(env, method, make_stepper):
    torch.manual_seed(0)
    actor, critic, normalizer = make_actor_critic(env)
    normalizer.update(batch(env, 100, n=500))
    kw = dict(action_spec=env.full_action_spec["action"], num_qvalue_nets=2, policy_noise=0.2,
              noise_clip=0.5)
    loss = (TD3Loss(actor, critic, loss_function="l2", **kw) if method == "td3"
            else RGCACLoss(actor, critic, beta=0.01, **kw))
    loss.make_value_estimator(gamma=0.98)
    oa = torch.optim.Adam(trainable(loss.actor_network_params), lr=1e-3)
    oc = torch.optim.Adam(trainable(loss.qvalue_network_params), lr=1e-3)
    if method == "td3":
        stepper = make_stepper(oa, oc)
    else:
        stepper = make_stepper(oa, oc, torch.optim.Adam([loss.log_lambda], lr=1e-2))
    return loss, stepper, SoftUpdate(loss, tau=0.05)


def run(env, loss, stepper, target, steps=STEPS):
    trainer, outs = _Trainer(loss), []
    for k in range(steps):
        torch.manual_seed(1000 + k)       # the same smoothing noise on both paths
        outs.append(stepper.step(trainer, batch(env, k)))
        target.step()
    return outs


def assert_same(ref, new, outs_ref, outs_new):
    for a, b in zip(outs_ref, outs_new):
        assert set(a.keys()) == set(b.keys())
        for key in a.keys():
            torch.testing.assert_close(b[key], a[key], rtol=1e-4, atol=1e-5, msg=key)
    for name in ("actor_network_params", "qvalue_network_params",
                 "target_actor_network_params", "target_qvalue_network_params"):
        for key, p in getattr(ref, name).items(True, True):
            torch.testing.assert_close(getattr(new, name).get(key), p, rtol=1e-4, atol=1e-5,
                                       msg=f"{name}{key}")


def test_fused_td3_equals_torchrl(env):
    ref = agent(env, "td3", lambda oa, oc: TD3OptimizationStepper(oa, oc, policy_update_delay=2))
    new = agent(env, "td3", lambda oa, oc: FusedTD3OptimizationStepper(
        oa, oc, policy_update_delay=2, fused=True))
    outs_ref, outs_new = run(env, *ref), run(env, *new)
    assert new[1].core(new[0]) is not None       # really took the fused path
    assert outs_new[1]["loss_actor"] != 0 and outs_new[0]["loss_actor"] == 0
    assert_same(ref[0], new[0], outs_ref, outs_new)
    assert new[1].state_dict().keys() == ref[1].state_dict().keys()


def test_fused_rgcac_equals_loss_methods(env):
    ref = agent(env, "rgcac", lambda oa, oc, ol: RGCACOptimizationStepper(oa, oc, ol, fused=False))
    new = agent(env, "rgcac", lambda oa, oc, ol: RGCACOptimizationStepper(oa, oc, ol, fused=True))
    outs_ref, outs_new = run(env, *ref), run(env, *new)
    assert new[1].core(new[0]) is not None and ref[1].core(ref[0]) is None
    assert outs_new[-1]["lambda"] != 1.0          # the dual variable moved
    assert_same(ref[0], new[0], outs_ref, outs_new)
    torch.testing.assert_close(new[0].log_lambda, ref[0].log_lambda)


def test_fused_rgcac_needs_the_perturbed_observation(env):
    loss, stepper, _ = agent(env, "rgcac", lambda oa, oc, ol: RGCACOptimizationStepper(
        oa, oc, ol, fused=True))
    td = batch(env, 0).exclude("observation_perturbed")
    stepper.step(_Trainer(loss), td)          # critic-only step: not needed
    with pytest.raises(KeyError, match="observation_perturbed"):
        stepper.step(_Trainer(loss), td)


def test_auto_falls_back_for_other_networks_and_special_batches(env):
    actor = TensorDictModule(nn.Sequential(nn.LazyLinear(4), nn.Tanh()),
                             in_keys=["observation"], out_keys=["action"])

    class Q(nn.Module):
        def __init__(self):
            super().__init__()
            self.net = nn.LazyLinear(1)

        def forward(self, obs, action):
            return self.net(torch.cat([obs, action], -1))
    critic = TensorDictModule(Q(), in_keys=["observation", "action"],
                              out_keys=["state_action_value"])
    td = batch(env, 0)
    actor(td.clone())
    critic(td.clone())
    loss = TD3Loss(actor, critic, action_spec=env.full_action_spec["action"], loss_function="l2")
    loss.make_value_estimator(gamma=0.98)
    oa = torch.optim.Adam(trainable(loss.actor_network_params))
    oc = torch.optim.Adam(trainable(loss.qvalue_network_params))
    auto = FusedTD3OptimizationStepper(oa, oc)
    out = auto.step(_Trainer(loss), td)
    assert auto.core(loss) is None and torch.isfinite(out["loss_qvalue"])
    with pytest.raises(Unsupported):
        FusedTD3OptimizationStepper(oa, oc, fused=True).step(_Trainer(loss), td)
    with pytest.raises(ValueError, match="fused"):
        FusedTD3OptimizationStepper(oa, oc, fused="yes")
    # a batch with priority weights takes TorchRL's path (which applies them)
    loss2, stepper, _ = agent(env, "td3", lambda oa, oc: FusedTD3OptimizationStepper(oa, oc))
    assert stepper.core(loss2) is not None
    assert not stepper.core(loss2).supports(batch(env, 0).set("priority_weight", torch.ones(B)))
