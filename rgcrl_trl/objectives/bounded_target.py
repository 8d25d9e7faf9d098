"""Critic targets clipped to the range of the discounted return (the original HER code's
``clip_return``): ``y = clip(r + gamma * (1 - terminated) * V', low, high)``.

With the sparse goal reward ``r in {-1, 0}`` (:class:`rgcrl_trl.envs.GoalReward`) every
discounted return lies in ``[-1 / (1 - gamma), 0]`` (:func:`sparse_return_bounds`). A
bootstrapped target outside it is an error of the target critics, and clipping it keeps the
critics' own errors from feeding on themselves; the HER code clips its DDPG targets this
way. Off by default (``optim.clip_target=false``): the paper does not clip.

:class:`BoundedTD0Estimator` is TorchRL's :class:`~torchrl.objectives.value.TD0Estimator`
with its ``value_estimate`` clamped, so every loss that takes its target from its value
estimator (TorchRL's ``SACLoss``, ``TD3Loss``) gets the bounds; the project's TD3-family
losses, which compute the same TD(0) target themselves, clamp it with :meth:`bound`
(:class:`rgcrl_trl.objectives.td3.GoalConditionedTD3Loss`). TorchRL builds the estimator
inside ``make_value_estimator``, so :func:`bound_value_targets` swaps the estimator the loss
just built for a bounded one with the same discount, value network and keys.

Example:
    >>> loss.make_value_estimator(gamma=0.95)
    >>> bound_value_targets(loss, *sparse_return_bounds(0.95))   # targets in [-20, 0]
"""
from __future__ import annotations

from dataclasses import asdict

import torch
from torchrl.objectives import LossModule
from torchrl.objectives.value import TD0Estimator

__all__ = ["BoundedTD0Estimator", "bound_value_targets", "sparse_return_bounds"]


def sparse_return_bounds(gamma: float) -> tuple[float, float]:
    """``(-1 / (1 - gamma), 0)``: the range of the discounted return of a ``{-1, 0}``
    reward (``gamma = 1``: ``(-inf, 0)``)."""
    if not 0 < gamma <= 1:
        raise ValueError(f"sparse_return_bounds: gamma={gamma!r} must be in (0, 1]")
    return (-1.0 / (1.0 - gamma) if gamma < 1 else float("-inf")), 0.0


class BoundedTD0Estimator(TD0Estimator):
    """:class:`~torchrl.objectives.value.TD0Estimator` whose targets are clamped to
    ``[low, high]``.

    Keyword Args:
        low, high: the bounds (``low < high``; either may be infinite).
        **td0_kwargs: as ``TD0Estimator`` (``gamma``, ``value_network``, ...).
    """

    def __init__(self, *, low: float, high: float, **td0_kwargs):
        low, high = float(low), float(high)
        if not low < high:   # also refuses nan
            raise ValueError(f"BoundedTD0Estimator: need low < high, got low={low}, high={high}")
        super().__init__(**td0_kwargs)
        self.low, self.high = low, high

    def bound(self, target: torch.Tensor) -> torch.Tensor:
        """``clamp(target, low, high)``."""
        return target.clamp(self.low, self.high)

    def value_estimate(self, tensordict, *args, **kwargs) -> torch.Tensor:
        return self.bound(super().value_estimate(tensordict, *args, **kwargs))


def bound_value_targets(loss: LossModule, low: float, high: float) -> BoundedTD0Estimator:
    """Replace ``loss``'s TD(0) value estimator (the one ``loss.make_value_estimator`` built)
    by a :class:`BoundedTD0Estimator` with the same discount, value network and keys, and
    return it. Raises ``ValueError`` if the loss uses another estimator."""
    estimator = loss.value_estimator
    if type(estimator) is not TD0Estimator:
        raise ValueError(f"bound_value_targets: {type(loss).__name__} uses a "
                         f"{type(estimator).__name__}; clipped targets are defined for TD(0) only")
    bounded = BoundedTD0Estimator(low=low, high=high, gamma=estimator.gamma.item(),
                                  value_network=estimator.value_network,
                                  average_rewards=estimator.average_rewards,
                                  deactivate_vmap=estimator.deactivate_vmap,
                                  device=estimator.gamma.device)
    bounded.set_keys(**asdict(estimator.tensor_keys))
    # LossModule.value_estimator's setter, called as such: a plain ``loss.value_estimator =``
    # is intercepted by nn.Module.__setattr__, which registers a submodule of that name and
    # leaves the estimator the loss reads unchanged
    LossModule.value_estimator.fset(loss, bounded)
    return bounded
