"""The original HER code's L2 penalty on the actor's actions (an option, off by default).

OpenAI baselines' HER (Andrychowicz et al. 2017's code, ``her/ddpg.py``) adds to DDPG's actor
loss ``action_l2 * mean((pi(s||g) / a_max)^2)`` with ``action_l2 = 1``. It keeps the tanh
head off its bounds. Neither the paper (Table I, Eq. 24-25) nor TorchRL's ``TD3Loss`` /
``DDPGLoss`` has it, so every method of the project trains without it by default
(``optim.action_l2: 0.0``). Without it a deterministic actor can collapse onto the bounds and
stay there (measured in ``docs/results.md``, "Actor saturation").

The per-sample term is :func:`action_l2_penalty` (one place); :class:`GoalConditionedTD3Loss`
and :class:`~rgcrl_trl.objectives.rgcac.RGCACLoss` add it in their ``actor_loss`` when their
``action_l2`` is not 0, and :class:`PenalisedDDPGLoss` adds it to TorchRL's ``DDPGLoss``
(RDDPG-HER). SAC has no deterministic actor: ``recipes/sac_her.py`` refuses a nonzero value.

Example:
    >>> loss = GoalConditionedTD3Loss(actor, critic, action_spec=spec, action_l2=1.0)
    >>> loss_actor, _ = loss.actor_loss(batch)   # -Q_1(s, pi(s||g), g) + 1.0 * mean((pi/a_max)^2)
"""
from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.objectives import DDPGLoss

__all__ = ["action_l2_penalty", "check_action_l2", "PenalisedDDPGLoss"]


def action_l2_penalty(action: torch.Tensor, max_action) -> torch.Tensor:
    """``mean_i (a_i / a_max,i)^2`` over the last (action) dim: one value per sample."""
    return (action / max_action).pow(2).mean(-1)


def check_action_l2(action_l2) -> float:
    """``action_l2`` as a float, or a ``ValueError`` naming it unless it is a finite number >= 0."""
    if not (isinstance(action_l2, (int, float)) and not isinstance(action_l2, bool)
            and math.isfinite(action_l2) and action_l2 >= 0):
        raise ValueError(f"action_l2 must be a finite number >= 0, got {action_l2!r}")
    return float(action_l2)


class PenalisedDDPGLoss(DDPGLoss):
    """TorchRL's :class:`~torchrl.objectives.DDPGLoss` with ``action_l2 * mean((pi / a_max)^2)``
    added to its ``loss_actor``.

    Args:
        actor_network, value_network, and every other keyword: as ``DDPGLoss``.
        max_action: the actor's action bound ``a_max`` (a number or a tensor of the action's
            shape, e.g. ``env.full_action_spec["action"].space.high``).
        action_l2: the penalty's weight (0: exactly ``DDPGLoss``).
    """

    def __init__(self, actor_network, value_network, *, max_action, action_l2: float = 0.0,
                 **ddpg_kwargs):
        super().__init__(actor_network, value_network, **ddpg_kwargs)
        self.action_l2 = check_action_l2(action_l2)
        # not persistent: the state_dict stays DDPGLoss's, so RDDPG checkpoints load both ways
        self.register_buffer("max_action", torch.as_tensor(max_action, dtype=torch.float32),
                             persistent=False)
        if not (self.max_action > 0).all():
            raise ValueError(f"max_action must be > 0, got {max_action!r}")

    def loss_actor(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, dict]:
        loss_actor, metadata = super().loss_actor(tensordict)
        if self.action_l2 == 0:
            return loss_actor, metadata
        # DDPGLoss does not return pi(s||g): run the actor once more on its live parameters
        inputs = tensordict.select(*self.actor_network.in_keys, strict=False).detach()
        with self.actor_network_params.to_module(self.actor_network):
            action = self.actor_network(inputs).get(self.actor_network.out_keys[0])
        penalty = action_l2_penalty(action, self.max_action)
        weights = self._maybe_get_priority_weight(tensordict)
        return loss_actor + self.action_l2 * self._reduce_loss(
            penalty, tensordict=tensordict, weights=weights), metadata
