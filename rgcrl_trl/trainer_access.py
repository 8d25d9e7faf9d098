"""What the project reads from a ``torchrl.trainers.Trainer`` that TorchRL 0.15 has no public
API for, each in one function, so that a TorchRL upgrade breaks here and in
``tests/test_layout.py``, not silently in the recipes.

=========================  ==========================  =====================================
function                   reads                       why no public API does it
=========================  ==========================  =====================================
:func:`optim_count`        ``trainer._optim_count``    the learning-step counter is only in
                                                       ``state_dict()["state"]`` (a full copy)
:func:`stop_requested`     ``trainer._stop_training``  ``request_stop()`` sets it; nothing
                                                       reads it back
:func:`registered_modules` ``trainer._modules``        ``register_module`` has no getter
:func:`run_shutdown_hooks` ``trainer._shutdown_hook``  the ``shutdown`` stage's hooks run only
                                                       at the end of ``train()``
=========================  ==========================  =====================================
"""
from __future__ import annotations

from torchrl.trainers import Trainer

__all__ = ["optim_count", "registered_modules", "run_shutdown_hooks", "stop_requested"]


def optim_count(trainer: Trainer) -> int:
    """Learning steps done so far."""
    return int(trainer._optim_count)


def stop_requested(trainer: Trainer) -> bool:
    """Whether ``request_stop`` (e.g. from ``stop_on_signal``) ended or will end training."""
    return bool(trainer._stop_training)


def registered_modules(trainer: Trainer) -> list[str]:
    """Names of the modules registered with ``register_module``, less the fallback
    ``optimizer``."""
    return [k for k in trainer._modules if k != "optimizer"]


def run_shutdown_hooks(trainer: Trainer) -> None:
    """Run the hooks of the ``shutdown`` stage (final evaluation, checkpoint.pt, summary)
    without training: a run resumed after its last episode only needs these."""
    trainer._shutdown_hook()
