"""The losses that train: GoalConditionedTD3Loss is TorchRL's TD3Loss, both losses still give
the recorded numbers of 6 learning steps (tests/data/golden_learning_steps.json, written by
tests/golden_learning_steps.py), and an older checkpoint loads and acts as it did."""
import json

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.objectives import SoftUpdate, TD3Loss
from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

from golden_learning_steps import GOLDEN, STEPS, StubTrainer, TASK, batch, build, record
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic
from rgcrl_trl.objectives.rgcac import RGCACLoss, RGCACOptimizationStepper
from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
from rgcrl_trl.pipeline import trainable


@pytest.fixture(scope="module")
def env():
    return make_env(TASK, seed=0)


def assert_summaries_close(new: dict, ref: dict, rtol=1e-4):
    """Tolerances for the same code on another CPU, not for another equation: on another
    CPU the matmuls' summation order can move RGCAC's losses by ~7e-6 relative and its actor
    weights' sum by ~4e-5 absolute (the attack's gradient through the actor amplifies
    rounding). A changed equation moves the
    losses by far more than 1e-4 (beta 0.012 for 0.01 moves them by 34 %). The sum of ~1e5
    weights of mixed sign is ill-conditioned, so it is compared to 1e-4 of the weights' L2
    norm (sqrt of the sum of squares) rather than to its own size."""
    for method in ("td3", "rgcac"):
        for k, (a, b) in enumerate(zip(new[method]["steps"], ref[method]["steps"])):
            assert set(a) == set(b), (method, k)
            for key in b:
                assert a[key] == pytest.approx(b[key], rel=rtol, abs=1e-6), (method, k, key)
        for name, values in ref[method]["params"].items():
            got = new[method]["params"][name]
            if len(values) == 2:   # [sum, sum of squares]
                assert got[0] == pytest.approx(values[0], abs=rtol * values[1] ** 0.5), \
                    (method, name, "sum")
                assert got[1] == pytest.approx(values[1], rel=rtol / 10), (method, name, "sumsq")
            else:
                assert got == pytest.approx(values, rel=rtol, abs=1e-6), (method, name)


def test_six_learning_steps_give_the_recorded_losses_and_weights(env):
    """6 same-seed learning steps of TD3 and RGCAC (critic, actor, lambda, target updates)
    give the recorded losses and weights."""
    golden = json.loads(GOLDEN.read_text())
    assert golden["steps"] == STEPS
    new = record(build)
    assert_summaries_close(new, golden)
    assert new["rgcac"]["steps"][-1]["lambda"] != 1.0    # the dual variable moved


def test_td3_loss_is_torchrls_td3loss(env):
    """GoalConditionedTD3Loss (stacked critics) and TorchRL's TD3Loss (vmap over the critic
    module), stepped by TorchRL's TD3OptimizationStepper: the same losses and weights."""
    def run(td3_loss):
        loss, step, target = build(env, "td3", td3_loss=td3_loss)
        outs = []
        for k in range(STEPS):
            torch.manual_seed(1000 + k)
            outs.append(step(batch(env, k)))
            target.step()
        return loss, outs

    ours, ref = run(GoalConditionedTD3Loss), run(TD3Loss)
    assert ours[0].stacked_networks() is not None        # really the stacked path
    assert ours[1][1]["loss_actor"] != 0 and ours[1][0]["loss_actor"] == 0
    for a, b in zip(ours[1], ref[1]):
        for key in b.keys():
            torch.testing.assert_close(a[key], b[key], rtol=1e-4, atol=1e-5, msg=key)
    for key, p in ref[0].state_dict().items():
        torch.testing.assert_close(ours[0].state_dict()[key], p, rtol=1e-4, atol=1e-5, msg=key)


class Wrapped(nn.Module):
    """The project's network behind another module: not recognised as stacked-capable."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, *x):
        return self.net(*x)


def wrap(module):
    return TensorDictModule(Wrapped(module.module), in_keys=module.in_keys,
                            out_keys=module.out_keys)


def test_other_networks_go_through_their_module_with_the_same_equations(env):
    """With networks the stacked path does not know, the loss evaluates them through their
    TensorDict modules: the same numbers as the stacked path on the same weights."""
    for method in ("td3", "rgcac"):
        fast, slow = build(env, method), build(env, method, wrap=wrap)
        assert fast[0].stacked_networks() is not None and slow[0].stacked_networks() is None
        for k in range(4):
            td = batch(env, k)
            torch.manual_seed(k)
            a = fast[1](td.clone())
            torch.manual_seed(k)
            b = slow[1](td.clone())
            for key in a.keys():
                torch.testing.assert_close(b[key], a[key], rtol=1e-4, atol=1e-5,
                                           msg=f"{method} step {k} {key}")
            fast[2].step()
            slow[2].step()


def test_rgcac_stepper_attacks_only_the_batches_of_actor_steps(env):
    loss, _, _ = build(env, "rgcac")
    seen = []

    def attack(td):
        seen.append(len(seen))
        return td.set("observation_perturbed", td["observation"] + 0.1)

    oa = torch.optim.Adam(trainable(loss.actor_network_params), lr=1e-3)
    oc = torch.optim.Adam(trainable(loss.qvalue_network_params), lr=1e-3)
    ol = torch.optim.Adam([loss.log_lambda], lr=1e-2)
    stepper = RGCACOptimizationStepper(oa, oc, ol, attack=attack, policy_update_delay=2)
    trainer = StubTrainer(loss)
    for k in range(4):
        out = stepper.step(trainer, batch(env, k).exclude("observation_perturbed"))
        assert len(seen) == (k + 1) // 2, k
    assert out["f_mean"] > 0 and out["lambda"] != 1.0
    assert set(stepper.state_dict()) == {"update_counter", "optimizer_actor",
                                         "optimizer_critic", "optimizer_lambda"}


def test_a_checkpoint_of_the_hook_layout_loads_and_acts_the_same():
    """A recipe checkpoint of the older "hook layout" format (the dual step and the loss-side
    attack as Trainer hooks; tests/data, trimmed to the policy and loss):
    load_policy gives the same actions, and its loss state loads strictly into RGCACLoss."""
    from rgcrl_trl.run_files import load_checkpoint
    from rgcrl_trl.evaluate import load_policy

    path = GOLDEN.parent / "rgcrl_reach_checkpoint_hook_layout.pt"
    ref = json.loads(path.with_suffix(".json").read_text())
    actor, normalizer, cfg = load_policy(path)
    g = torch.Generator().manual_seed(ref["input_seed"])
    obs = torch.randn(8, 6, generator=g) * ref["obs_scale"]
    goal = torch.randn(8, 3, generator=g) * ref["obs_scale"]
    action = actor(TensorDict({"observation": obs, "desired_goal": goal}, [8]))["action"]
    torch.testing.assert_close(action, torch.tensor(ref["actions"]), rtol=0, atol=1e-6)
    env = make_env(cfg["env"]["task"], seed=0)
    a, c, _ = make_actor_critic(env)
    loss = RGCACLoss(a, c, action_spec=env.full_action_spec["action"], num_qvalue_nets=2)
    loss.load_state_dict(load_checkpoint(path)["loss"], strict=True)
