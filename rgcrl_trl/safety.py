"""Non-finite values never train silently: observations, losses and gradients are checked.

* every collected episode: each floating-point entry (observations, goals, rewards, actions)
  must be finite, else :class:`NonFiniteError` names the key, the episode and the env step;
* every loss term the optimisation stepper asks the trainer for (``trainer.compute_loss``,
  which TorchRL's steppers and ours call for the whole loss or for a sub-loss such as
  ``value_loss``): the ``loss_*`` entries, or the sub-loss, must be finite;
* every gradient (a step pre-hook on each optimiser): all gradients must be finite before
  the optimiser moves the parameters.

``mode="raise"`` (default) raises :class:`NonFiniteError` naming the component (the loss
term or the optimiser and its parameter) and the learning step. ``mode="skip"`` drops that
optimiser step instead (its gradients are cleared, so nothing moves) and counts it in
``skipped``; a non-finite *observation* always raises, because it means a broken env.

:func:`check_finite` is the input check of the attacks and the losses: a ``ValueError`` that
names the entry holding inf or nan, before any arithmetic turns it into a silent NaN.
"""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.trainers import Trainer, TrainerHookBase

from rgcrl_trl.trainer_access import optim_count

MODES = ("raise", "skip")


def check_finite(entries: dict, where: str) -> None:
    """Raise ``ValueError`` naming the first entry of ``entries`` (``{key: tensor}``) that
    holds inf or nan.

    One fused test per call: an entry holds inf or nan exactly when its minimum or maximum
    is not finite, so one ``isfinite(...).all()`` over the entries' extremes decides (one
    reduction pass per entry; ``isfinite`` over every element was 3x slower on this CPU
    build). The per-key search runs only when it fails."""
    values = [v for v in entries.values() if v.is_floating_point() and v.numel()]
    if not values:
        return
    extremes = torch.stack([x for v in values for x in torch.aminmax(v)])
    if bool(torch.isfinite(extremes).all()):
        return
    for key, value in entries.items():
        if value.is_floating_point() and not bool(torch.isfinite(value).all()):
            raise ValueError(f"{where}: the entry {key!r} holds non-finite values (inf or nan)")


class NonFiniteError(FloatingPointError):
    """A NaN or inf reached training; the message names where and when."""


class NonFiniteGuard(TrainerHookBase):
    """Checks a Trainer's collected batches, its loss outputs and its optimisers' gradients.

    Args:
        loss_module: the Trainer's loss (its ``loss_*`` outputs are checked after each call).
        optimizers: ``{name: torch.optim.Optimizer}`` whose gradients are checked before
            each step (names appear in the error message).
        mode: ``"raise"`` or ``"skip"`` (see the module docstring).
    """

    def __init__(self, loss_module: torch.nn.Module, optimizers: dict[str, torch.optim.Optimizer],
                 mode: str = "raise"):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
        self.mode = mode
        self.optimizers = optimizers
        self.trainer: Trainer | None = None
        self.skipped = 0
        self._bad_loss: str | None = None  # set by the loss check, read by the optimiser hooks
        self.loss_name = type(loss_module).__name__
        self._handles = []
        for name, opt in optimizers.items():
            self._handles.append(opt.register_step_pre_hook(self._make_grad_check(name)))
        # parameter names for the messages: the loss module's, else "group<i>.param<j>"
        module_names = {id(p): n for n, p in loss_module.named_parameters()}
        self._names = {name: {id(p): module_names.get(id(p), pname)
                              for pname, p in _named_params(opt)}
                       for name, opt in optimizers.items()}

    def _where(self) -> str:
        if self.trainer is None:
            return ""
        return (f" at learning step {optim_count(self.trainer)} "
                f"(env step {self.trainer.collected_frames})")

    def check_batch(self, batch: TensorDictBase) -> TensorDictBase:
        """``batch_process``: every float entry of the collected episode must be finite."""
        for key, value in batch.items(include_nested=True, leaves_only=True):
            if isinstance(value, torch.Tensor) and value.is_floating_point():
                bad = ~torch.isfinite(value)
                if bad.any():
                    step = int(bad.reshape(bad.shape[0], -1).any(-1).nonzero()[0]) \
                        if bad.ndim else 0
                    frames = self.trainer.collected_frames if self.trainer is not None else 0
                    raise NonFiniteError(
                        f"non-finite value in the collected episode: key {key!r} at step {step} "
                        f"of the episode starting at env step {frames} (the env returned NaN/inf)")
        return batch

    def check_loss(self, output, method: str | None = None) -> None:
        """A loss output (the loss's TensorDict, or a sub-loss's ``(loss, metadata)``) must be
        finite: raise, or in ``skip`` mode mark the step so that its optimiser step is dropped."""
        self._bad_loss = None
        if isinstance(output, TensorDictBase):
            terms = {k: v for k, v in output.items()
                     if isinstance(k, str) and k.startswith("loss_")}
        elif isinstance(output, tuple) and output and isinstance(output[0], torch.Tensor):
            terms = {f"{method}()": output[0]}
        else:
            return
        for key, value in terms.items():
            if not torch.isfinite(value).all():
                msg = f"non-finite {key}={value.detach().flatten()[:4].tolist()} from " \
                      f"{self.loss_name}{self._where()}"
                if self.mode == "raise":
                    raise NonFiniteError(msg)
                self._bad_loss = msg

    def _make_grad_check(self, opt_name: str):
        def check(optimizer, args, kwargs) -> None:
            bad_param = _first_nonfinite_grad(optimizer, self._names[opt_name])
            if bad_param is None and self._bad_loss is None:
                return
            if self.mode == "raise":
                raise NonFiniteError(f"non-finite gradient of {bad_param} in optimiser "
                                     f"{opt_name!r}{self._where()}")
            self.skipped += 1
            optimizer.zero_grad(set_to_none=True)  # Adam skips parameters without gradients
        return check

    def state_dict(self) -> dict[str, Any]:
        return {"skipped": self.skipped}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.skipped = int(state_dict["skipped"])

    def register(self, trainer: Trainer, name: str = "nonfinite_guard"):
        """Checks the trainer's collected batches (``batch_process``) and every loss its
        stepper computes: ``trainer.compute_loss`` (TorchRL's public entry point for a
        stepper's losses) is wrapped, on this trainer only, to pass its output to
        :meth:`check_loss`."""
        self.trainer = trainer
        trainer.register_op("batch_process", self.check_batch)
        trainer.register_module(name, self)
        compute_loss = trainer.compute_loss

        def checked_compute_loss(sub_batch, method=None):
            output = compute_loss(sub_batch, method)
            self.check_loss(output, method)
            return output

        trainer.compute_loss = checked_compute_loss


def _first_nonfinite_grad(optimizer: torch.optim.Optimizer, names: dict[int, str]) -> str | None:
    """The name of the first parameter whose gradient holds a NaN or inf, else ``None``.

    One fused 2-norm over all gradients (``torch.nn.utils.get_total_norm``) decides: it is
    NaN or inf exactly when some element is, or when finite gradients overflow float32 (then
    the per-parameter scan below finds nothing and the step goes on). ``isfinite(g).all()``
    on every parameter, the scan that names the culprit, runs only when the norm is not
    finite (its cost: ``docs/benchmarks.md``, "Levers")."""
    grads = [p.grad for group in optimizer.param_groups for p in group["params"]
             if p.grad is not None]
    if not grads or torch.isfinite(torch.nn.utils.get_total_norm(grads)):
        return None
    for group in optimizer.param_groups:
        for p in group["params"]:
            if p.grad is not None and not torch.isfinite(p.grad).all():
                return names.get(id(p), "?")
    return None


def _named_params(optimizer: torch.optim.Optimizer):
    """``(name, param)`` for an optimiser's parameters: ``group<i>.param<j>``."""
    for i, group in enumerate(optimizer.param_groups):
        for j, p in enumerate(group["params"]):
            yield f"group{i}.param{j} {tuple(p.shape)}", p


def find_optimizers(*holders) -> dict[str, torch.optim.Optimizer]:
    """The optimisers that steppers / hooks hold, by attribute name."""
    found = {k: v for h in holders for k, v in vars(h).items()
             if isinstance(v, torch.optim.Optimizer)}
    if not found:
        raise ValueError(f"none of {[type(h).__name__ for h in holders]} holds a "
                         "torch.optim.Optimizer attribute")
    return found
