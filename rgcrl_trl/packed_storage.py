"""A replay storage that keeps every key of one transition in one contiguous row.

TorchRL's :class:`~torchrl.data.LazyTensorStorage` allocates one tensor per key, so reading
``B`` random transitions touches ``B`` random rows of each of the ~17 keys an episode has
(observation, goals, action, reward, flags, their ``next`` copies): at 1e6 transitions
these are ~17 cache misses per transition, and HER sampling slows as the buffer grows
(measured in ``docs/benchmarks.md``). :class:`RowPackedTensorStorage` allocates instead one
``uint8`` buffer of shape ``[max_size, *element_shape, row_bytes]`` and exposes every key as a
typed, strided view into its own byte range of the row. Writes (``set``, ``extend``) go
through the views as usual, so the storage behaves as a ``LazyTensorStorage``; readers that
know the layout (:meth:`gather`, used by :class:`rgcrl_trl.her.HindsightReplayBuffer`) fetch all
keys of a transition with one ``index_select`` of ~230 contiguous bytes.

The layout is fixed by the first element written (keys sorted by element size, largest
first, so every view is aligned; the row is padded to 8 bytes). It is built only for a CPU
tensordict of tensors with ``ndim=1``; anything else (a plain tensor, non-tensor leaves,
another device, ``ndim > 1``) falls back to ``LazyTensorStorage``'s own allocation, and
:attr:`packed` is then ``None``. Memory is that of ``LazyTensorStorage`` plus the row padding.

What it does not do: keys added after the first write are not packed (readers check
:attr:`packed` and fall back), and ``load_state_dict`` of TorchRL's storage format into an
uninitialised storage replaces the views by plain tensors (again :attr:`packed` is ``None``).
"""
from __future__ import annotations

import math

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage

__all__ = ["RowPackedTensorStorage"]


class RowPackedTensorStorage(LazyTensorStorage):
    """``LazyTensorStorage`` whose keys are views into one row-major byte buffer.

    Args and keyword args: those of :class:`~torchrl.data.LazyTensorStorage`.

    Attributes:
        layout: after the first write, ``[(key, dtype, byte_offset, n_bytes, feature_shape)]``.
        row_bytes: bytes per stored step.
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.layout: list[tuple[NestedKey, torch.dtype, int, int, tuple[int, ...]]] = []
        self.row_bytes = 0
        self._buffer: torch.Tensor | None = None
        self._packed_td: TensorDictBase | None = None

    @property
    def packed(self) -> torch.Tensor | None:
        """The ``[max_size * prod(element_shape), row_bytes]`` byte buffer, or ``None`` when
        the tensordict in use is not the packed one (fallback, or replaced by a load)."""
        if self._packed_td is None or self._storage is not self._packed_td:
            return None
        return self._buffer.flatten(0, -2)

    def _packable(self, data) -> bool:
        if not isinstance(data, TensorDictBase) or self.ndim != 1 or self.shared_init:
            return False
        if self.device not in ("auto", None) and torch.device(self.device).type != "cpu":
            return False
        if data.device is not None and data.device.type != "cpu":
            return False
        leaves = list(data.items(include_nested=True, leaves_only=True))
        return bool(leaves) and all(isinstance(v, torch.Tensor) and v.layout == torch.strided
                                    for _, v in leaves)

    def _init_standard(self, data) -> None:
        if not self._packable(data):
            return super()._init_standard(data)
        if self.device == "auto":
            self.device = data.device or torch.device("cpu")
        shape = (self.max_size, *data.shape)
        leaves = sorted(data.items(include_nested=True, leaves_only=True),
                        key=lambda kv: -kv[1].element_size())   # stable: largest first, aligned
        layout, offset = [], 0
        for key, value in leaves:
            feature = tuple(value.shape[data.ndim:])
            n_bytes = math.prod(feature) * value.element_size()
            layout.append((key, value.dtype, offset, n_bytes, feature))
            offset += n_bytes
        self.row_bytes = -(-offset // 8) * 8
        self._buffer = torch.empty(*shape, self.row_bytes, dtype=torch.uint8)
        out = self._views(self._buffer, layout, shape)
        if any(name is not None for name in (data.names if data._has_names() else ())):
            out.names = [None, *data.names]
        self.layout = layout
        self._packed_td = out
        self._storage = out
        self.initialized = True

    @staticmethod
    def _views(buffer: torch.Tensor, layout, batch_shape) -> TensorDict:
        out = TensorDict({}, batch_size=batch_shape)
        for key, dtype, offset, n_bytes, feature in layout:
            view = buffer[..., offset:offset + n_bytes].view(dtype)
            out.set(key, view.unflatten(-1, feature) if feature else view.squeeze(-1))
        return out

    def gather(self, flat_index: torch.Tensor) -> TensorDict:
        """All keys at the flat step indices ``flat_index`` (``[B]``, over ``max_size * T``
        steps) with one row gather; the entries are views into the gathered ``[B, row_bytes]``.
        Requires :attr:`packed` to be set."""
        packed = self.packed
        if packed is None:
            raise RuntimeError("RowPackedTensorStorage.gather: the storage is not packed "
                               "(not written yet, a fallback layout, or replaced by a load)")
        rows = packed.index_select(0, flat_index)
        return self._views(rows, self.layout, flat_index.shape)
