"""Optimisation steppers shared by the recipes, and their gradient clipping."""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.trainers import OptimizationStepper, Trainer

__all__ = ["SummedLossStepper", "clip_gradients"]


def clip_gradients(optimizer: torch.optim.Optimizer, clip_grad_norm: bool,
                   clip_norm: float | None) -> float:
    """The gradient norm of the optimiser's parameters, clipped as a torchrl Trainer's
    ``clip_grad_norm`` / ``clip_norm`` say (by norm, or by value when ``clip_grad_norm`` is
    false); the norm before clipping is returned."""
    params = [p for group in optimizer.param_groups for p in group["params"]]
    if clip_grad_norm and clip_norm is not None:
        return float(torch.nn.utils.clip_grad_norm_(params, clip_norm))
    grads = [p.grad.detach().pow(2).sum() for p in params if p.grad is not None]
    norm = float(torch.stack(grads).sum().sqrt()) if grads else 0.0
    if clip_norm is not None:
        torch.nn.utils.clip_grad_value_(params, clip_norm)
    return norm


class SummedLossStepper(OptimizationStepper):
    """One optimiser step on the sum of a loss's ``loss_*`` entries, with its own optimiser.

    TorchRL's :class:`~torchrl.trainers.DefaultOptimizationStepper` does the same with
    ``trainer.optimizer``; this one owns the optimiser (typically one Adam with a parameter
    group, and learning rate, per network: actor, critic, SAC's temperature) so that
    :func:`rgcrl_trl.pipeline.make_trainer` needs none, and checkpoints its state. Right for
    losses whose terms touch disjoint parameters (TorchRL's ``SACLoss`` and ``DDPGLoss``
    detach the critic in the actor loss and the log-probability in the temperature loss),
    where one backward of the sum equals one backward per term. Returns the loss's detached
    scalar outputs plus ``grad_norm`` (clipped when the trainer's ``clip_norm`` is set).
    """

    def __init__(self, optimizer: torch.optim.Optimizer, zero_grad_set_to_none: bool = True):
        self.optimizer = optimizer
        self.zero_grad_set_to_none = zero_grad_set_to_none

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        losses = trainer.compute_loss(sub_batch)
        sum(v for k, v in losses.items() if k.startswith("loss_")).backward()
        grad_norm = clip_gradients(self.optimizer, trainer.clip_grad_norm, trainer.clip_norm)
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=self.zero_grad_set_to_none)
        out = {k: v.detach() for k, v in losses.items() if v.numel() == 1}  # scalars only
        out["grad_norm"] = torch.tensor(grad_norm)
        return TensorDict(out, [])

    def state_dict(self) -> dict[str, Any]:
        return {"optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.optimizer.load_state_dict(state_dict["optimizer"])
