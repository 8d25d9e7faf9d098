"""panda-gym tasks as TorchRL envs, and the vectorised goal reward used for relabelling.

``make_env("Reach", seed=0)`` returns a :class:`torchrl.envs.GymWrapper` over
``PandaReach-v3`` whose tensordicts carry ``observation``, ``achieved_goal``,
``desired_goal``, ``reward``, ``done``/``terminated``/``truncated`` and, after a step,
``("next", "is_success")``.

Episode length (paper, Sec. IV-B: "1 episode contains 50 time steps"). panda-gym v3 sets
``terminated = is_success``, which would end an episode early on success and give episodes
of varying length. By default (``terminate_on_success=False``) we drop that termination:
every episode lasts exactly ``max_episode_steps`` (50) steps and ends by truncation, the
agent keeps being rewarded for *staying* at the goal, and the critic bootstraps through the
success state (reaching a goal is not a terminal event of the robot's dynamics; this is also
what the original HER implementation does with its fixed-horizon Fetch tasks). Success of an
episode is ``("next", "is_success")`` at its last step. Pass ``terminate_on_success=True``
to keep panda-gym's behaviour (the episode-storage replay buffer of :mod:`rgcrl_trl.her`
then refuses the variable-length episodes with a clear error).

Grasp start (``grasp_start=p``, PickAndPlace only; a departure from the paper, off by
default). With probability ``p`` a reset ends with the cube held between the closed fingers
at the position panda-gym sampled for it (the arm is placed there by inverse kinematics, the
fingers close on the cube for two simulator steps). It is the curriculum of the HER paper
(Andrychowicz et al. 2017, Sec. 4.1), which started half of the training episodes from a
grasped state. Whether a reset is a grasp start is drawn from that reset's seed, so seeded
runs and resumed runs repeat exactly. Use it for training envs only: a test env must start
from panda-gym's own reset.

What this module does not do: it does not normalise observations (that lives in the
policy/critic input path, :class:`rgcrl_trl.models.InputNormalizer`, so an attack on raw
observations composes with it) and it does not concatenate observation and goal.
"""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Categorical, Composite
from torchrl.envs import GymWrapper
from torchrl.envs.gym_like import BaseInfoDictReader


#: Short task names of the paper mapped to panda-gym v3 ids.
TASKS = {
    "Reach": "PandaReach-v3",
    "Push": "PandaPush-v3",
    "PickAndPlace": "PandaPickAndPlace-v3",
}

EPISODE_STEPS = 50  # paper, Sec. IV-B


def panda_ids() -> list[str]:
    """Every panda-gym id registered in gymnasium."""
    return sorted(k for k in gym.registry if k.startswith("Panda"))


def resolve_task(task: str) -> str:
    """Map ``"Reach"`` / ``"Push"`` / ``"PickAndPlace"`` or a panda-gym id to a gym id.

    Raises:
        ValueError: naming the bad value and listing the valid ones.
    """
    if not isinstance(task, str):
        raise TypeError(f"task must be a string, got {type(task).__name__}: {task!r}")
    if task in TASKS:
        return TASKS[task]
    ids = panda_ids()
    if task in ids:
        return task
    raise ValueError(
        f"unknown task {task!r}; valid tasks are {sorted(TASKS)} or any panda-gym id: {ids}"
    )


class GoalReward(torch.nn.Module):
    """Vectorised torch twin of panda-gym's ``Task.compute_reward`` and ``is_success``.

    ``reward = -(||ag - g||_2 > threshold)`` (sparse) or ``-||ag - g||_2`` (dense), over the
    last dimension, for any batch shape; the output keeps a trailing singleton dimension to
    match TorchRL's ``reward`` spec. Valid for the distance-based tasks (Reach, Push, Slide,
    PickAndPlace, Stack); Flip measures an angle and is refused by :func:`make_env`.
    """

    def __init__(self, distance_threshold: float = 0.05, reward_type: str = "sparse"):
        super().__init__()
        if reward_type not in ("sparse", "dense"):
            raise ValueError(f"reward_type must be 'sparse' or 'dense', got {reward_type!r}")
        if not distance_threshold > 0:
            raise ValueError(f"distance_threshold must be > 0, got {distance_threshold!r}")
        self.distance_threshold = float(distance_threshold)
        self.reward_type = reward_type

    def distance(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        return torch.linalg.vector_norm(achieved_goal - desired_goal, dim=-1, keepdim=True)

    def is_success(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        return self.distance(achieved_goal, desired_goal) < self.distance_threshold

    def forward(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        d = self.distance(achieved_goal, desired_goal)
        if self.reward_type == "sparse":
            return -(d > self.distance_threshold).to(achieved_goal.dtype)
        return -d

    def extra_repr(self) -> str:
        return f"distance_threshold={self.distance_threshold}, reward_type={self.reward_type!r}"


class SuccessInfoReader(BaseInfoDictReader):
    """Reads panda-gym's ``info["is_success"]`` (a Python bool) into ``("next", "is_success")``.

    torchrl's ``default_info_dict_reader`` fails on the plain bool; this converts it.
    """

    def __init__(self):
        self._spec = Composite(is_success=Categorical(2, shape=(1,), dtype=torch.bool))

    def __call__(self, info_dict: dict[str, Any], tensordict: TensorDictBase) -> TensorDictBase:
        value = info_dict.get("is_success", False)
        tensordict.set("is_success", torch.as_tensor(value, dtype=torch.bool).reshape(1))
        return tensordict

    @property
    def info_spec(self) -> Composite:
        return self._spec


class _PandaFixes(gym.Wrapper):
    """Two fixes to panda-gym v3's ``RobotTaskEnv``, and the optional grasp start.

    * Seeding: its ``reset(seed=None)`` re-seeds the task's goal/object sampler from OS
      entropy (``seeding.np_random(None)``), so episodes after the first are not reproducible
      even when the first reset was seeded. Here every unseeded reset gets a seed drawn from
      a generator that the last seeded reset initialised.
    * Optionally drops ``terminated = is_success`` so episodes keep their fixed length.
    * With ``grasp_start > 0``, that share of resets ends with the cube grasped
      (:meth:`_grasp_object`, module docstring).
    """

    def __init__(self, env, terminate_on_success: bool, grasp_start: float = 0.0):
        super().__init__(env)
        self.terminate_on_success = terminate_on_success
        self.grasp_start = float(grasp_start)
        self._seeds = np.random.default_rng()
        self._last_seed: int | None = None   # the seed of the latest reset (for resuming)
        self._replay_seed: int | None = None

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._seeds = np.random.default_rng(seed)
        elif self._replay_seed is not None:  # first reset after set_rng_state: redo the last one
            seed, self._replay_seed = self._replay_seed, None
        else:
            seed = int(self._seeds.integers(2**31 - 1))
        self._last_seed = int(seed)
        obs, info = self.env.reset(seed=seed, options=options)
        if self.grasp_start > 0 and is_grasp_start(seed, self.grasp_start):
            obs, info = self._grasp_object()
        return obs, info

    def _grasp_object(self):
        """Close the gripper on the cube where it lies; the observation of that state."""
        base = self.env.unwrapped
        robot, sim, task = base.robot, base.sim, base.task
        target = sim.get_base_position("object")
        down = np.array([1.0, 0.0, 0.0, 0.0])  # the end-effector orientation panda-gym's ee control uses
        for _ in range(GRASP_IK_ITERATIONS):  # IK from the neutral pose is approximate: iterate
            arm = robot.inverse_kinematics(link=robot.ee_link, position=target, orientation=down)[:7]
            robot.set_joint_angles(np.concatenate([arm, [GRASP_OPEN_FINGER, GRASP_OPEN_FINGER]]))
        robot.control_joints(np.concatenate([arm, [0.0, 0.0]]))  # hold the arm, close the fingers
        for _ in range(GRASP_SETTLE_STEPS):
            sim.step()
        # the observation RobotTaskEnv.reset would return, from the public getters
        obs = {"observation": np.concatenate([robot.get_obs(), task.get_obs()]).astype(np.float32),
               "achieved_goal": task.get_achieved_goal().astype(np.float32),
               "desired_goal": task.get_goal().astype(np.float32)}
        info = {"is_success": task.is_success(obs["achieved_goal"], task.get_goal())}
        return obs, info

    def get_rng_state(self) -> dict:
        return {"seeds": self._seeds.bit_generator.state, "last_seed": self._last_seed}

    def set_rng_state(self, state: dict) -> None:
        """Restore :meth:`get_rng_state`; the next reset repeats the saved latest reset (the
        episode the env was at when the state was taken), and later ones continue the sequence."""
        self._seeds = np.random.default_rng()
        self._seeds.bit_generator.state = state["seeds"]
        self._replay_seed = state["last_seed"]

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated and self.terminate_on_success, truncated, info


#: grasp start: IK iterations, each finger's opening while the arm is placed (m, the cube's
#: half-width), simulator steps for the closing fingers to settle on the cube
GRASP_IK_ITERATIONS = 5
GRASP_OPEN_FINGER = 0.02
GRASP_SETTLE_STEPS = 2


def is_grasp_start(reset_seed: int, share: float) -> bool:
    """Whether the reset seeded with ``reset_seed`` is a grasp start, for a ``share`` of resets.

    Drawn from its own stream of the reset's seed (not from the goal sampler), so the goals
    and object positions are those of the normal reset with the same seed."""
    return bool(np.random.default_rng([int(reset_seed), 1]).random() < share)


@contextlib.contextmanager
def _quiet_c_stdout():
    """Silence the ``argv[0]=...`` lines that pybullet's C code prints on every env creation."""
    sys.stdout.flush()
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # stdout replaced by a non-file object
        yield
        return
    saved = os.dup(fd)
    try:
        with open(os.devnull, "w") as devnull:
            os.dup2(devnull.fileno(), fd)
            yield
    finally:
        try:  # flush C stdio's buffer while it still points at /dev/null
            ctypes.CDLL(None).fflush(None)
        except (OSError, AttributeError):
            pass
        os.dup2(saved, fd)
        os.close(saved)


with _quiet_c_stdout():
    import panda_gym  # noqa: F401,E402  (registers the Panda* ids; pybullet prints on import)


def make_env(
    task: str,
    *,
    seed: int | None = None,
    max_episode_steps: int = EPISODE_STEPS,
    terminate_on_success: bool = False,
    reward_type: str | None = None,
    grasp_start: float = 0.0,
    device: str | torch.device = "cpu",
) -> GymWrapper:
    """Build a panda-gym task as a TorchRL env (see the module docstring for the episode rule).

    Args:
        task: ``"Reach"``, ``"Push"``, ``"PickAndPlace"`` or any panda-gym id.
        seed: seeds the simulator (goal and object sampling) when given.
        max_episode_steps: fixed episode length (default 50, as in the paper).
        terminate_on_success: keep panda-gym's early termination on success.
        reward_type: ``"sparse"`` or ``"dense"``; ``None`` keeps the id's own type.
        grasp_start: share of resets that start with the cube grasped (module docstring;
            PickAndPlace-like tasks only, for training envs only).

    :func:`goal_reward_fn` gives the :class:`GoalReward` equal to the task's ``compute_reward``.
    """
    gym_id = resolve_task(task)
    if "Flip" in gym_id:
        raise ValueError(
            f"task {task!r}: Flip rewards an angle distance, which GoalReward does not implement"
        )
    if not (isinstance(max_episode_steps, int) and max_episode_steps > 0):
        raise ValueError(f"max_episode_steps must be a positive int, got {max_episode_steps!r}")
    if not (isinstance(grasp_start, (int, float)) and 0.0 <= grasp_start <= 1.0):
        raise ValueError(f"grasp_start must be a share in [0, 1], got {grasp_start!r}")
    kwargs = {} if reward_type is None else {"reward_type": reward_type}
    with _quiet_c_stdout():
        genv = gym.make(gym_id, max_episode_steps=max_episode_steps, **kwargs)
    if grasp_start > 0 and not _can_grasp(genv.unwrapped):
        genv.close()
        raise ValueError(f"grasp_start={grasp_start!r} needs a task with a free gripper and an "
                         f"object (PickAndPlace); {gym_id} has none")
    genv = _PandaFixes(genv, terminate_on_success, grasp_start)
    env = GymWrapper(genv, device=device)
    env.set_info_dict_reader(SuccessInfoReader())
    if seed is not None:
        env.set_seed(int(seed))
    return env


def _can_grasp(base) -> bool:
    """A free gripper and one body named ``"object"`` (PickAndPlace; not Push, Slide, Stack)."""
    if base.robot.block_gripper:
        return False
    try:
        base.sim.get_base_position("object")
    except KeyError:
        return False
    return True


def _panda_fixes(env) -> _PandaFixes:
    base = env
    while hasattr(base, "base_env"):  # TransformedEnv
        base = base.base_env
    inner = base._env
    while not isinstance(inner, _PandaFixes):
        if not hasattr(inner, "env"):
            raise TypeError(f"{type(env).__name__} was not built by rgcrl_trl.envs.make_env")
        inner = inner.env
    return inner


def env_rng_state(env) -> dict:
    """The goal/object sampler's seed sequence of an env from :func:`make_env` (checkpoints)."""
    return _panda_fixes(env).get_rng_state()


def set_env_rng_state(env, state: dict) -> None:
    """Restore :func:`env_rng_state`; reset the env afterwards (the next reset repeats the
    episode start the env was at when the state was taken)."""
    _panda_fixes(env).set_rng_state(state)


def panda_task(env) -> Any:
    """The panda-gym ``Task`` object behind a TorchRL env built by :func:`make_env`."""
    base = env
    while hasattr(base, "base_env"):  # TransformedEnv
        base = base.base_env
    # Gymnasium 1.x does not forward attributes through wrappers: go through ``unwrapped``.
    return base._env.unwrapped.task


def goal_reward_fn(env) -> GoalReward:
    """The :class:`GoalReward` of the env's task (threshold and reward type read from it)."""
    task = panda_task(env)
    return GoalReward(task.distance_threshold, task.reward_type)
