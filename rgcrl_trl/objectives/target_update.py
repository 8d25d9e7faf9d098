"""The target networks' Polyak update (Table I's tau; RGCRL's Eq. 18), as TorchRL's
:class:`~torchrl.objectives.SoftUpdate` does it, with less Python per step.

``theta' <- (1 - tau) theta' + tau theta`` for every (target, source) parameter pair of a
loss module. :class:`PolyakUpdate` is a ``SoftUpdate``: the same constructor, ``init_``,
``state_dict`` (so checkpoints written with ``SoftUpdate`` load into it and back), the
same result. Only ``step`` differs.

Why not ``SoftUpdate.step`` itself: on every call it walks the loss's TensorDicts (the
target names, a ``requires_grad`` scan, a ``.data`` TensorDict and a TensorDict ``lerp_``
per network). On the recipes' 3-layer actor and twin critic that Python work costs several
times the arithmetic (measured in docs/benchmarks.md, "Levers"). Here the pairs are found once, by
name, from the loss's public ``named_buffers`` / ``named_parameters`` (TorchRL stores
the target of ``<net>_params.<leaf>`` as the buffer ``target_<net>_params.<leaf>``), and
each step is one in-place ``lerp_`` per tensor.

What it does not do: it holds the tensors found at construction, so a loss whose parameter
tensors are *replaced* (not updated in place, as optimisers and ``load_state_dict`` do)
needs a new updater; the optimisers hold the same tensors and would need new ones too.
"""
from __future__ import annotations

import torch
from torchrl.objectives import LossModule, SoftUpdate

__all__ = ["PolyakUpdate"]

_TARGET = "target_"


class PolyakUpdate(SoftUpdate):
    """:class:`~torchrl.objectives.SoftUpdate` with a one-pass ``step``.

    Args:
        loss_module: the loss whose target parameters are updated.
        eps, tau: as ``SoftUpdate`` (one of the two; ``tau = 1 - eps``).
    """

    def __init__(self, loss_module: LossModule, *, eps: float | None = None,
                 tau: float | None = None):
        super().__init__(loss_module, eps=eps, tau=tau)
        params = dict(loss_module.named_parameters())
        self._pairs = [(target, params[name[len(_TARGET):]])
                       for name, target in loss_module.named_buffers()
                       if name.startswith(_TARGET) and name[len(_TARGET):] in params]
        if not self._pairs:
            raise ValueError(f"{type(loss_module).__name__} has no target parameters to update "
                             f"(no 'target_<net>_params' buffer matches a parameter)")

    def step(self) -> None:
        if not self.initialized:
            raise RuntimeError(f"{type(self).__name__} must be initialized "
                               f"(`{type(self).__name__}.init_()`) before calling step()")
        weight = 1.0 - self.eps
        with torch.no_grad():
            for target, source in self._pairs:
                target.lerp_(source, weight)
