"""Hindsight experience replay as a replay-buffer Transform (paper, Sec. III-B, Eq. 10).

The replay buffer stores whole episodes: one storage element is one episode of ``T`` steps
(a tensordict of batch shape ``[T]``), so a buffer of 1e6 transitions holds 1e6 / T
episodes and wraps around one whole episode at a time. Sampling ``B`` elements returns
``[B, T]`` episodes; :class:`HERTransform` then, for each episode,

1. draws a time step ``t ~ U{0, ..., T-1}`` (uniform over transitions, as episodes have
   the same length);
2. with probability ``relabel_ratio`` (0.8, i.e. k = 4 relabelled goals per real one)
   replaces the goal by an achieved goal of the same episode, chosen by ``strategy``:

   * ``"future"``: ``("next", "achieved_goal")`` at ``t' ~ U{t, ..., T-1}``, i.e. the goal
     reached in one of the states ``s_{t+1} ... s_T`` (Andrychowicz et al. 2017);
   * ``"final"``: the achieved goal of the last state, ``t' = T-1``;
   * ``"episode"``: ``t' ~ U{0, ..., T-1}``;

3. writes the goal to ``desired_goal`` and ``("next", "desired_goal")`` and recomputes
   everything that depends on it: ``("next", "reward") = r(("next", "achieved_goal"), g)``
   and, if present, ``("next", "is_success")``.

It returns ``[B]`` transitions. As a plain Transform the cost is O(B * T) gathered by the
storage plus O(B) here; :class:`HindsightReplayBuffer` (what :func:`make_her_replay_buffer` builds)
skips the whole-episode gather and reads the two steps of each episode that relabelling
needs, O(B), with the same draws and the same result; its storage,
:class:`~rgcrl_trl.packed_storage.RowPackedTensorStorage`, keeps all keys of a step in one
row, so each sampled step is one contiguous read (timings: ``docs/benchmarks.md``). On ``extend``
(the inverse pass) it checks that what is written really is whole episodes of length ``T``.

What it does not do: variable-length episodes (an episode that ends before ``T`` steps is
refused; ``make_env``'s default fixed 50-step episodes never do), prioritised sampling, or
relabelling of keys other than the goal, reward and success flag. ``terminated`` is not
recomputed: with ``make_env``'s default, success is not terminal.

Example:
    >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    >>> her = HERTransform(reward_fn=goal_reward_fn(env), episode_length=50)
    >>> rb = TensorDictReplayBuffer(storage=LazyTensorStorage(20_000), batch_size=256,
    ...                             transform=her)
    >>> rb.extend(episode.unsqueeze(0))   # one [50] episode from the collector
    >>> batch = rb.sample()               # [256] relabelled transitions
"""
from __future__ import annotations

from typing import Callable

import torch
from tensordict import NestedKey, TensorDictBase
from torchrl.data import TensorDictReplayBuffer
from torchrl.envs.transforms import Transform

from rgcrl_trl.packed_storage import RowPackedTensorStorage

STRATEGIES = ("future", "final", "episode")


class HERTransform(Transform):
    """Relabels sampled episodes ``[B, T]`` into hindsight transitions ``[B]`` (see module doc).

    Args:
        reward_fn: ``reward_fn(achieved_goal, desired_goal) -> reward`` with a trailing
            singleton dim; :class:`rgcrl_trl.envs.GoalReward` (``goal_reward_fn(env)``).
            If it has an ``is_success`` method, the success flag is recomputed with it.
            ``None`` keeps every reward and success flag as stored; only without
            relabelling (``relabel_ratio=0``), e.g. for a reward the goals do not determine
            (the learned adversary's ``"divergence"`` reward).
        episode_length: ``T``; written episodes must have this length.
        relabel_ratio: probability that a transition gets a hindsight goal (0.8, k = 4).
        strategy: ``"future"`` (default), ``"final"`` or ``"episode"``.
        achieved_goal_key, desired_goal_key, reward_key, success_key, done_key: tensordict
            keys (the ``next`` entries are derived: ``("next", key)``).
        relabelled_key: where each sampled transition's relabel flag is written (bool
            ``[B]``, True for a hindsight goal; ``"relabelled"``); RGCAC's
            ``robust_goals="desired"`` reads it.
        generator: optional ``torch.Generator`` for the draws (else torch's global RNG).
    """

    def __init__(
        self,
        reward_fn: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
        episode_length: int,
        *,
        relabel_ratio: float = 0.8,
        strategy: str = "future",
        achieved_goal_key: NestedKey = "achieved_goal",
        desired_goal_key: NestedKey = "desired_goal",
        reward_key: NestedKey = "reward",
        success_key: NestedKey = "is_success",
        done_key: NestedKey = "done",
        relabelled_key: NestedKey = "relabelled",
        generator: torch.Generator | None = None,
    ):
        super().__init__(in_keys=[], out_keys=[])
        if strategy not in STRATEGIES:
            raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
        if not (0.0 <= float(relabel_ratio) <= 1.0):
            raise ValueError(f"relabel_ratio must be in [0, 1], got {relabel_ratio!r}")
        if not (isinstance(episode_length, int) and episode_length > 0):
            raise ValueError(f"episode_length must be a positive int, got {episode_length!r}")
        if reward_fn is None and float(relabel_ratio) > 0:
            raise ValueError(f"reward_fn=None keeps the stored rewards, which is wrong for a "
                             f"relabelled goal: it needs relabel_ratio=0, got {relabel_ratio!r}")
        self.__dict__["reward_fn"] = reward_fn  # not a submodule: holds no state to save
        self.episode_length = episode_length
        self.relabel_ratio = float(relabel_ratio)
        self.strategy = strategy
        self.generator = generator
        nxt = lambda k: ("next", *((k,) if isinstance(k, str) else k))  # noqa: E731
        self.desired_goal_key = desired_goal_key
        self.relabelled_key = relabelled_key
        self.next_desired_goal_key = nxt(desired_goal_key)
        self.next_achieved_goal_key = nxt(achieved_goal_key)
        self.next_reward_key = nxt(reward_key)
        self.next_success_key = nxt(success_key)
        self.next_done_key = nxt(done_key)

    # -- sampling side ---------------------------------------------------------------
    def _draw_steps(self, batch: int, device) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Return ``(t, t_goal, relabel)``: transition step, goal step, relabel mask; all [B]."""
        T, g = self.episode_length, self.generator
        u = torch.rand(3, batch, generator=g, device=device)
        t = (u[0] * T).long().clamp_max(T - 1)
        if self.strategy == "future":
            t_goal = t + ((u[1] * (T - t)).long()).clamp_max(T - 1 - t)
        elif self.strategy == "final":
            t_goal = torch.full_like(t, T - 1)
        else:  # episode
            t_goal = (u[1] * T).long().clamp_max(T - 1)
        relabel = u[2] < self.relabel_ratio
        return t, t_goal, relabel

    def _check_episodes(self, tensordict: TensorDictBase, what: str) -> None:
        if tensordict.ndim < 2 or tensordict.shape[-1] != self.episode_length:
            raise ValueError(
                f"HERTransform: the replay buffer stores whole episodes of "
                f"{self.episode_length} steps; {what} has batch shape "
                f"{tuple(tensordict.shape)}. Write episodes as [n_episodes, "
                f"{self.episode_length}] (e.g. collector batch.unsqueeze(0))."
            )

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._check_episodes(tensordict, "the sampled batch")
        episodes = tensordict.reshape(-1, self.episode_length)
        B = episodes.shape[0]
        t, t_goal, relabel = self._draw_steps(B, episodes.device)
        rows = torch.arange(B, device=episodes.device)
        out = episodes[rows, t]  # [B] transitions (gathers every key)
        future_ag = episodes.get(self.next_achieved_goal_key)[rows, t_goal]
        return self._relabel(out, future_ag, relabel).reshape(*tensordict.shape[:-1])

    def sample_from_storage(self, episodes: TensorDictBase, index: torch.Tensor,
                            packed: RowPackedTensorStorage | None = None) -> TensorDictBase:
        """``forward(episodes[index])`` without gathering whole episodes (the two-step gather).

        ``episodes`` is the ``[N, T]`` tensordict behind a storage, ``index`` the ``[B]``
        sampled episode indices. Reads only the transition step of each sampled episode and
        the next achieved goal at its goal step; the random draws, in the same order, and the
        result are those of :meth:`forward` on ``episodes[index]``. With ``packed`` (the
        :class:`~rgcrl_trl.packed_storage.RowPackedTensorStorage` holding ``episodes``) the
        transition step is one row gather instead of one gather per key.
        """
        T = self.episode_length
        B = index.shape[0]
        t, t_goal, relabel = self._draw_steps(B, index.device)
        flat_t, flat_goal = index * T + t, index * T + t_goal
        if packed is not None:
            out = packed.gather(flat_t)
        else:
            out = episodes.apply(lambda x: x.flatten(0, 1).index_select(0, flat_t),
                                 batch_size=[B])
        future_ag = episodes.get(self.next_achieved_goal_key).flatten(0, 1).index_select(
            0, flat_goal)
        return self._relabel(out, future_ag, relabel)

    def _relabel(self, out: TensorDictBase, future_ag: torch.Tensor,
                 relabel: torch.Tensor) -> TensorDictBase:
        goal = torch.where(relabel.unsqueeze(-1), future_ag, out.get(self.desired_goal_key))
        out.set(self.relabelled_key, relabel)
        out.set(self.desired_goal_key, goal)
        out.set(self.next_desired_goal_key, goal)
        if self.reward_fn is None:          # relabel_ratio == 0: the stored rewards stand
            return out
        achieved = out.get(self.next_achieved_goal_key)
        reward = out.get(self.next_reward_key)
        out.set(self.next_reward_key, self.reward_fn(achieved, goal).to(reward.dtype))
        is_success = getattr(self.reward_fn, "is_success", None)
        if is_success is not None and self.next_success_key in out.keys(True):
            out.set(self.next_success_key, is_success(achieved, goal))
        return out

    # -- writing side (ReplayBuffer.extend calls inv) ----------------------------------
    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._check_episodes(tensordict, "the data written")
        done = tensordict.get(self.next_done_key, None)
        if done is not None and done[..., :-1, :].any():
            raise ValueError(
                "HERTransform: an episode ends before its last step; variable-length episodes "
                "are not supported (build the env with terminate_on_success=False and make "
                "the collector's frames_per_batch a multiple of the episode length)"
            )
        return tensordict

    def inv(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._inv_call(tensordict)

    def extra_repr(self) -> str:
        return (f"strategy={self.strategy!r}, relabel_ratio={self.relabel_ratio}, "
                f"episode_length={self.episode_length}")


class HindsightReplayBuffer(TensorDictReplayBuffer):
    """``TensorDictReplayBuffer`` of whole episodes whose ``sample`` gathers two steps only.

    (Not ``torchrl.data.HERReplayBuffer``, TorchRL's own and different implementation, which
    crashes once its storage is full in torchrl 0.15; the name keeps the two apart.)

    With exactly one transform, a :class:`HERTransform`, a ``[N, T]`` tensor storage and a
    plain sampler, :meth:`_sample` draws the episode indices from the sampler and lets
    :meth:`HERTransform.sample_from_storage` read the transition step and the goal step of
    each episode, instead of gathering ``B`` whole episodes of ``T`` steps and then picking
    from them. Same random draws in the same order, same batch (``tests/test_her.py``), about
    ``T / 2`` times less data read. On a :class:`RowPackedTensorStorage` the transition step
    is one row gather (all keys at once). Any other set-up (several transforms, a sample unit,
    pinned memory, generation tracking, a custom collate function) takes
    ``TensorDictReplayBuffer``'s own path.
    """

    def __init__(self, *args, **kwargs):
        self._custom_collate = kwargs.get("collate_fn") is not None
        super().__init__(*args, **kwargs)

    def _her(self) -> HERTransform | None:
        transform = self._transform
        if (transform is None or len(transform) != 1 or not isinstance(transform[0], HERTransform)
                or self._custom_collate or self._sample_unit is not None or self._pin_memory
                or getattr(self.writer, "tracks_generations", False)
                or getattr(self.storage, "ndim", 1) != 1
                or not isinstance(getattr(self.storage, "_storage", None), TensorDictBase)):
            return None
        return transform[0]

    def _sample(self, batch_size: int):
        her = self._her()
        if her is None:
            return super()._sample(batch_size)
        with self._replay_lock, self._write_lock:
            index, info = self.sampler.sample(self.storage, batch_size)
            if not (isinstance(index, torch.Tensor) and index.ndim == 1):
                raise RuntimeError(f"HindsightReplayBuffer: the sampler returned an index of type "
                                   f"{type(index).__name__}; expected a 1-D tensor")
            info["index"] = index
            storage = self.storage
            packed = storage if getattr(storage, "packed", None) is not None else None
            data = her.sample_from_storage(storage._storage, index, packed)
        return data, info


def make_her_replay_buffer(
    reward_fn,
    *,
    episode_length: int,
    buffer_transitions: int = 1_000_000,
    batch_size: int = 256,
    relabel_ratio: float = 0.8,
    strategy: str = "future",
    generator: torch.Generator | None = None,
    prefetch: int | None = None,
    device: str | torch.device = "cpu",
) -> HindsightReplayBuffer:
    """A :class:`HindsightReplayBuffer` of whole episodes with :class:`HERTransform` attached.

    ``buffer_transitions`` counts transitions (Table I: 1e6); the storage holds
    ``buffer_transitions // episode_length`` episodes, on ``device``.
    """
    from torchrl.data.replay_buffers import RandomSampler

    n_episodes = buffer_transitions // episode_length
    if n_episodes < 1:
        raise ValueError(
            f"buffer_transitions={buffer_transitions} holds no whole episode of "
            f"{episode_length} steps"
        )
    if not (isinstance(batch_size, int) and batch_size > 0):
        raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
    return HindsightReplayBuffer(
        storage=RowPackedTensorStorage(n_episodes, device=device),   # a step's keys in one row
        sampler=RandomSampler(),
        batch_size=batch_size,
        transform=HERTransform(reward_fn, episode_length, relabel_ratio=relabel_ratio,
                               strategy=strategy, generator=generator),
        prefetch=prefetch,
    )
