"""Collection in a worker process, overlapped with learning (``collector.overlap=true``).

:class:`OverlappedCollector` steps the simulator in a second process while the learner takes
its ``L`` learning steps, one whole episode per batch as the recipes' synchronous
``torchrl.collectors.Collector``. The behaviour policy of the worker is a copy of the
learner's, synced only between episodes, with a fixed lag of one episode:

* Number the episodes 0, 1, 2, ... in the order the learner receives them. Episode ``k + 1``
  is collected with the behaviour policy (actor weights *and* input-normaliser statistics)
  as it is when episode ``k`` reaches the learner: after the learning steps that followed
  episode ``k - 1``, with the normaliser fed episodes ``0 .. k - 1``. Episodes 0 and 1 are
  collected with the initial policy. (The synchronous collector collects episode ``k + 1``
  after the learning on episode ``k``: one episode less of lag.)
* The weights are copied by value when episode ``k`` arrives, before the learner touches
  them, and loaded by the worker before its first step of episode ``k + 1``: they never
  change inside an episode, and what the worker sees does not depend on timing. Two runs
  with one seed are identical.

What the learner sees is unchanged: every episode goes through the trainer's
``batch_process`` hooks in order (the normaliser is fed each one, the replay buffer stores
each one), and the loss-side attack and the evaluations run in the learner's process on its
own networks.

Exact resume: the worker's env (its goal-sampler seed sequence, :func:`rgcrl_trl.envs.env_rng_state`)
and its torch RNG (the exploration noise) are returned with every episode;
:meth:`OverlappedCollector.state_dict` waits for the episode in flight and saves it, unused,
with the worker's state after it. A run restored from it gets that episode next and asks for
the one after with its restored weights, which is what the uninterrupted run does.

Why not torchrl's ``AsyncCollector`` / ``MultiAsyncCollector`` (torchrl 0.15): their
``update_at_each_batch`` gives the same lag on paper, but (1) the episode in flight lives in
a queue inside the collector's iterator, out of reach of ``state_dict``, so a checkpoint
cannot hold it; (2) their worker's ``state_dict`` holds neither the env's goal-sampler state
nor the torch RNG of the exploration noise; (3) a worker whose queue times out while the
learner is busy (an evaluation) goes on collecting with the weights it has, so the lag
depends on timing; (4) the weights are shared through shared memory that aliases the
learner's tensors, and the project's normaliser is not a submodule of the policy, so it
would not be synced. The worker below is about a hundred lines of ``torch.multiprocessing``.

What it does not do: one worker, one env (no vectorised collection); no
``update_policy_weights_`` (the sync is the collector's own, between episodes); the worker
ignores SIGINT and SIGTERM (the learner stops it), and ends when the learner's end of the
pipe closes.
"""
from __future__ import annotations

import copy
import io
import signal
import time
import traceback
from collections import OrderedDict
from typing import Any, Callable

import torch
import torch.multiprocessing as mp
from tensordict import TensorDict, TensorDictBase
from torchrl.collectors import BaseCollector

__all__ = ["OverlappedCollector"]

_POLL_S = 1.0   # how often a waiting learner checks that the worker is alive


def _dumps(obj) -> bytes:
    """Tensors by value (``torch.save`` to bytes): nothing is shared with the other process."""
    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _loads(data: bytes):
    return torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)


def _episode_to_dict(td: TensorDictBase) -> dict:
    return {"data": td.to_dict(), "batch_size": list(td.batch_size), "names": list(td.names)}


def _episode_from_dict(d: dict) -> TensorDictBase:
    td = TensorDict(d["data"], batch_size=d["batch_size"])
    if any(name is not None for name in d["names"]):
        td.names = d["names"]
    return td


def _worker_state(env) -> dict:
    from rgcrl_trl.envs import env_rng_state

    return {"env": env_rng_state(env), "torch_rng": torch.get_rng_state()}


def _worker(conn, env_fn, modules: dict, frames_per_batch: int, seed: int, threads: int):
    """The worker process: build the env and a ``Collector`` on the copied policy, then serve
    ``collect`` (load the weights sent, collect one episode), ``restore``, ``reset`` and
    ``close`` requests, in order, one at a time."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)    # the learner handles signals and stops us
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    try:
        from torchrl.collectors import Collector

        from rgcrl_trl.envs import set_env_rng_state

        torch.set_num_threads(threads)
        torch.manual_seed(seed)
        env = env_fn()
        collector = Collector(env, modules["policy"], frames_per_batch=frames_per_batch,
                              total_frames=-1, auto_register_policy_transforms=False)
        batches = None
        while True:
            try:
                kind, payload = _loads(conn.recv_bytes())
            except EOFError:   # the learner is gone
                return
            if kind == "collect":
                for name, state in payload.items():
                    modules[name].load_state_dict(state)
                if batches is None:
                    batches = iter(collector)
                episode = next(batches)
                conn.send_bytes(_dumps(("episode", {"episode": _episode_to_dict(episode),
                                                     "worker": _worker_state(env)})))
            elif kind == "restore":
                torch.set_rng_state(payload["torch_rng"])
                set_env_rng_state(env, payload["env"])
                conn.send_bytes(_dumps(("ok", None)))
            elif kind == "reset":
                collector.reset()
                conn.send_bytes(_dumps(("ok", None)))
            elif kind == "close":
                collector.shutdown()
                conn.send_bytes(_dumps(("ok", None)))
                return
            else:
                raise ValueError(f"unknown request {kind!r}")
    except (BrokenPipeError, EOFError):
        return
    except BaseException:
        try:
            conn.send_bytes(_dumps(("error", traceback.format_exc())))
        except (BrokenPipeError, EOFError, OSError):
            pass


def _unsynced_normalizers(policy: torch.nn.Module, synced: dict) -> list[str]:
    """Names of the modules in ``policy`` that hold a shared, unregistered ``normalizer``
    (:mod:`rgcrl_trl.models`) that is not among the ``synced`` modules."""
    ids = {id(m) for m in synced.values()}
    return [name or type(policy).__name__ for name, m in policy.named_modules()
            if m.__dict__.get("normalizer") is not None and id(m.__dict__["normalizer"]) not in ids]


class OverlappedCollector(BaseCollector):
    """Whole episodes from a worker process, one episode ahead of the learner (module doc).

    Args:
        env_fn: a picklable callable returning the env (e.g. ``functools.partial(make_env,
            task, seed=seed, max_episode_steps=T)``); it is built in the worker.
        policy: the behaviour policy (a module); the worker runs a copy of it.
        frames_per_batch: env steps per batch; one episode (``T``) in the recipes.
        total_frames: env steps to yield in all (``-1``: no end).
        seed: seeds the worker's torch RNG (the exploration noise).
        sync: further modules whose state the worker's copy must follow, by name (the
            shared input normaliser, which is not a submodule of the policy). A policy that
            reads a normaliser not listed here is refused.
        threads: ``torch.set_num_threads`` in the worker.

    Example:
        >>> import functools
        >>> from rgcrl_trl.envs import make_env
        >>> from rgcrl_trl.models import make_actor_critic, make_exploration_policy
        >>> env = make_env("Reach", seed=0)
        >>> actor, _, normalizer = make_actor_critic(env)
        >>> collector = OverlappedCollector(functools.partial(make_env, "Reach", seed=0),
        ...     make_exploration_policy(actor, env), frames_per_batch=50, total_frames=100,
        ...     seed=0, sync={"normalizer": normalizer})
        >>> [episode.batch_size for episode in collector]
        [torch.Size([50]), torch.Size([50])]
        >>> collector.shutdown()
    """

    def __init__(self, env_fn: Callable[[], Any], policy: torch.nn.Module, *,
                 frames_per_batch: int, total_frames: int = -1, seed: int = 0,
                 sync: dict[str, torch.nn.Module] | None = None, threads: int = 1):
        super().__init__()
        if not (isinstance(frames_per_batch, int) and frames_per_batch > 0):
            raise ValueError(f"frames_per_batch must be a positive int, got {frames_per_batch!r}")
        if not (isinstance(total_frames, int) and (total_frames > 0 or total_frames == -1)):
            raise ValueError(f"total_frames must be a positive int or -1, got {total_frames!r}")
        sync = dict(sync or {})
        if "policy" in sync:
            raise ValueError("sync: 'policy' is the policy's own name; give the others")
        missing = _unsynced_normalizers(policy, sync)
        if missing:
            raise ValueError(f"the policy's modules {missing} read a shared normaliser that is "
                             f"not in sync=...: the worker's copy would never be updated")
        self.policy = policy
        self.modules = {"policy": policy, **sync}
        self.frames_per_batch = self.requested_frames_per_batch = frames_per_batch
        self.total_frames = total_frames
        self.init_random_frames = 0   # read by torchrl's Trainer
        self._frames = 0              # env steps yielded
        self._in_flight = False       # an episode was asked for and not received yet
        self._ready: dict | None = None    # a received episode not yielded yet, with its state
        self._worker_state: dict | None = None   # the worker's RNGs after its latest episode
        self.wait_s = 0.0   # wall seconds the learner waited for episodes (collection not hidden)
        # a deep copy on the CPU: pickling for the worker must not move the learner's own
        # tensors into shared memory, where the worker would read them as they change
        # (one deepcopy of them all, so the copied policy reads the copied normaliser)
        copies = copy.deepcopy(self.modules)
        for m in copies.values():
            m.to("cpu")
        ctx = mp.get_context("spawn")
        self._conn, child = ctx.Pipe()
        self._proc = ctx.Process(target=_worker, name="rgcrl-collector", daemon=True,
                                 args=(child, env_fn, copies, frames_per_batch, int(seed),
                                       int(threads)))
        self._proc.start()
        child.close()
        self._closed = False

    # ------------------------------------------------------------------ requests
    def _send(self, kind: str, payload=None) -> None:
        if self._closed:
            raise RuntimeError("OverlappedCollector: used after shutdown()")
        try:
            self._conn.send_bytes(_dumps((kind, payload)))
        except (BrokenPipeError, ConnectionResetError):
            self._proc.join(5)
            raise RuntimeError(f"the collector's worker process died (exit code "
                               f"{self._proc.exitcode}) before the learner's {kind!r} request; "
                               f"a script that builds it needs an `if __name__ == "
                               f"'__main__':` guard (it is started with 'spawn')") from None

    def _recv(self, expect: str):
        while not self._conn.poll(_POLL_S):
            if not self._proc.is_alive():
                raise RuntimeError(f"the collector's worker process died (exit code "
                                   f"{self._proc.exitcode}) while the learner waited for "
                                   f"{expect!r}")
        try:
            kind, payload = _loads(self._conn.recv_bytes())
        except EOFError:
            raise RuntimeError(f"the collector's worker process died (exit code "
                               f"{self._proc.exitcode}) while the learner waited for "
                               f"{expect!r}") from None
        if kind == "error":
            raise RuntimeError(f"the collector's worker process failed:\n{payload}")
        if kind != expect:
            raise RuntimeError(f"the collector's worker answered {kind!r}, expected {expect!r}")
        return payload

    def _request_episode(self) -> None:
        """Ask for the next episode with the policy as it is now (copied by value)."""
        weights = {name: {k: v.detach().cpu() for k, v in m.state_dict().items()}
                   for name, m in self.modules.items()}
        self._send("collect", weights)
        self._in_flight = True

    def _receive_episode(self) -> dict:
        t0 = time.perf_counter()
        got = self._recv("episode")
        self.wait_s += time.perf_counter() - t0
        self._in_flight = False
        self._worker_state = got["worker"]
        return got

    # ------------------------------------------------------------------ BaseCollector
    def iterator(self):
        while self.total_frames < 0 or self._frames < self.total_frames:
            if self._ready is None:
                if not self._in_flight:
                    self._request_episode()
                self._ready = self._receive_episode()
            episode = _episode_from_dict(self._ready["episode"])
            self._ready = None
            self._frames += episode.numel()
            if self.total_frames < 0 or self._frames < self.total_frames:
                self._request_episode()   # collected while the learner learns on `episode`
            yield episode

    def reset(self, *args, **kwargs) -> None:
        """Reset the worker's env (after :meth:`load_state_dict`: it repeats the saved episode
        start, as ``Collector.reset`` does after :func:`rgcrl_trl.envs.set_env_rng_state`)."""
        if self._in_flight:
            self._ready = self._receive_episode()
        self._send("reset")
        self._recv("ok")

    def state_dict(self) -> OrderedDict:
        """``frames`` yielded, the episode received or in flight and not yielded yet (waited
        for), and the worker's env and torch RNG states after it."""
        if self._in_flight:
            self._ready = self._receive_episode()
        return OrderedDict(frames=self._frames, worker=self._worker_state,
                           episode=None if self._ready is None else self._ready["episode"])

    def load_state_dict(self, state_dict: dict) -> None:
        if self._in_flight:   # asked for before the restore: not an episode of that run
            self._receive_episode()
        self._frames = int(state_dict["frames"])
        self._worker_state = state_dict["worker"]
        self._ready = None
        if state_dict.get("episode") is not None:
            self._ready = {"episode": state_dict["episode"], "worker": self._worker_state}
        if self._worker_state is not None:
            self._send("restore", self._worker_state)
            self._recv("ok")

    def set_seed(self, seed: int, static_seed: bool = False) -> int:
        raise NotImplementedError("OverlappedCollector: the worker's env is seeded by env_fn "
                                  "and its torch RNG by seed=..., at construction")

    def update_policy_weights_(self, *args, **kwargs) -> None:
        raise NotImplementedError("OverlappedCollector syncs the policy itself, between "
                                  "episodes (see rgcrl_trl.collection)")

    def shutdown(self, timeout: float | None = None, close_env: bool = True,
                 raise_on_error: bool = True) -> None:
        """Stop the worker (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._proc.is_alive():
                if self._in_flight:
                    self._receive_episode()
                self._conn.send_bytes(_dumps(("close", None)))
                self._recv("ok")
        except (RuntimeError, OSError, EOFError):
            if raise_on_error and self._proc.is_alive():
                raise
        finally:
            self._conn.close()
            self._proc.join(timeout if timeout is not None else 30)
            if self._proc.is_alive():
                self._proc.kill()
                self._proc.join()

    def __del__(self):
        try:
            self.shutdown(raise_on_error=False)
        except Exception:
            pass

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(frames_per_batch={self.frames_per_batch}, "
                f"total_frames={self.total_frames}, worker_pid={self._proc.pid})")
