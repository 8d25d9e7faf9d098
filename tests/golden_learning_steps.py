"""Golden learning steps: the losses and weights of 6 same-seed TD3 and RGCAC learning steps.

``python tests/golden_learning_steps.py`` runs :func:`build` (the project's losses and
steppers, as the recipes use them) for 6 learning steps of each method on synthetic batches
and writes their per-step outputs and final weight sums to
``tests/data/golden_learning_steps.json``; ``tests/test_losses.py`` checks that the code
still gives these numbers. A change that moves them is a change of what training computes:
rerun the generator only on purpose, after the equation tests (``tests/test_equations.py``)
show the new numbers are right.
"""
from __future__ import annotations

import json
from pathlib import Path

import torch
from tensordict import TensorDict

GOLDEN = Path(__file__).parent / "data" / "golden_learning_steps.json"
B, STEPS, TASK = 64, 6, "PickAndPlace"


def batch(env, seed, n=B, terminated_share=0.2):
    """A synthetic learning batch (every key a TD3 / RGCAC step reads), drawn from ``seed``."""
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


class StubTrainer:
    """What the steppers read from a torchrl Trainer."""
    clip_grad_norm, clip_norm, replay_buffer = True, None, None

    def __init__(self, loss):
        self.loss_module = loss

    def compute_loss(self, td, method=None):
        return self.loss_module(td) if method is None else getattr(self.loss_module, method)(td)


def summary(outs, loss) -> dict:
    """Per-step scalar outputs and, per parameter set, the sum and the sum of squares."""
    steps = [{k: float(v) for k, v in o.items() if v.numel() == 1} for o in outs]
    params = {}
    for name in ("actor_network_params", "qvalue_network_params",
                 "target_actor_network_params", "target_qvalue_network_params"):
        flat = torch.cat([p.detach().reshape(-1).double()
                          for p in getattr(loss, name).values(True, True)])
        params[name] = [float(flat.sum()), float((flat ** 2).sum())]
    if hasattr(loss, "log_lambda"):
        params["log_lambda"] = [float(loss.log_lambda.detach())]
    return {"steps": steps, "params": params}


def record(build) -> dict:
    """``build(env, method) -> (loss, step_fn, target)``; runs STEPS steps of each method."""
    from rgcrl_trl.envs import make_env

    env = make_env(TASK, seed=0)
    out = {}
    for method in ("td3", "rgcac"):
        loss, step, target = build(env, method)
        outs = []
        for k in range(STEPS):
            torch.manual_seed(1000 + k)   # the smoothing noise
            outs.append(step(batch(env, k)))
            target.step()
        out[method] = summary(outs, loss)
    return out


def build(env, method, *, td3_loss=None, wrap=None):
    """``(loss, step_fn, target)``: the networks, loss, optimisers and stepper of ``method``
    (``"td3"`` or ``"rgcac"``); ``td3_loss`` replaces the TD3 loss class, ``wrap`` wraps
    the networks (tests/test_losses.py)."""
    from torchrl.objectives import SoftUpdate
    from torchrl.trainers.algorithms.td3 import TD3OptimizationStepper

    from rgcrl_trl.models import make_actor_critic
    from rgcrl_trl.objectives.rgcac import RGCACLoss, RGCACOptimizationStepper
    from rgcrl_trl.objectives.td3 import GoalConditionedTD3Loss
    from rgcrl_trl.pipeline import trainable

    torch.manual_seed(0)
    actor, critic, normalizer = make_actor_critic(env)
    normalizer.update(batch(env, 100, n=500))
    if wrap is not None:
        actor, critic = wrap(actor), wrap(critic)
    kw = dict(action_spec=env.full_action_spec["action"], num_qvalue_nets=2, policy_noise=0.2,
              noise_clip=0.5)
    loss = ((td3_loss or GoalConditionedTD3Loss)(actor, critic, loss_function="l2", **kw)
            if method == "td3" else RGCACLoss(actor, critic, beta=0.01, **kw))
    loss.make_value_estimator(gamma=0.98)
    oa = torch.optim.Adam(trainable(loss.actor_network_params), lr=1e-3)
    oc = torch.optim.Adam(trainable(loss.qvalue_network_params), lr=1e-3)
    if method == "td3":
        stepper = TD3OptimizationStepper(oa, oc, policy_update_delay=2)
    else:
        stepper = RGCACOptimizationStepper(oa, oc, torch.optim.Adam([loss.log_lambda], lr=1e-2),
                                           policy_update_delay=2)
    trainer = StubTrainer(loss)
    return loss, lambda td: stepper.step(trainer, td), SoftUpdate(loss, tau=0.05)


if __name__ == "__main__":
    GOLDEN.write_text(json.dumps({"task": TASK, "batch": B, "steps": STEPS, **record(build)},
                                 indent=1) + "\n")
    print(f"wrote {GOLDEN}")
