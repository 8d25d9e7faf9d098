"""A learned adversary (SA-MDP's optimal adversary, Zhang et al. 2020/2021), goal-conditioned.

The adversary is a policy ``nu(s || g) = u in [-1, 1]^(2d)`` that perturbs what a *frozen*
victim observes, inside the same L1 balls as every attack of the zoo (Eq. 5):
``Delta - Delta_bar = project(r * u)`` per ball (``r`` its radius; :meth:`PerturbationSet.
project`, the exact Euclidean projection onto the ball, is its last layer), then
``s~ = Delta^m * s + Delta^a`` and the victim acts on ``(s~, g)``.

* :class:`AdversaryMDP` is the adversary's MDP as a TorchRL env Transform around the
  victim's env: the env's action becomes ``u``; before each step the victim's action on
  ``(s~, g)`` is computed and sent to the simulator; the reward is an
  :class:`AdversaryReward` of the next achieved goal and the goal: ``"failure"`` (default,
  the negated victim reward: +1 for every step the victim is not at the goal, 0 when it
  is), ``"distance"`` (shaped: the victim's distance to the goal in units of the success
  threshold, dense where the victim always succeeds) or ``"divergence"`` (shaped by Eq. 4:
  the failure plus a multiple of the victim's divergence ``f`` at the step). Any
  off-policy learner of this library trains on it (``recipes/adversary.py``: TD3, no
  hindsight relabelling: relabelling would change the victim's task). The replay buffer
  keeps each reward as the env gave it (``make_buffer(..., recompute_rewards=False)``): a
  buffer that recomputed rewards with the victim's reward function would train the
  adversary to help the victim.
* ``output_map="director"`` is PA-AD's split (Sun et al. 2022): the adversary outputs a
  direction ``u in [-1, 1]^A`` in the victim's *action* space (4 numbers on panda-gym
  instead of 2d = 36-50), and :func:`director_delta` turns it into the vertex of the balls
  that moves the victim's action furthest along ``u`` to first order (one victim forward
  and backward per step: white-box access to the victim, as the gradient attacks have).
  RL then only has to learn *where* to push the victim, not the state perturbation.
* :class:`LearnedAttack` is the trained adversary as an attack of the zoo (``--attack
  learned:<path>`` in :mod:`rgcrl_trl.evaluate` and the sweep).

What it does not do: the adversary observes the clean state and goal only (not the victim's
action or its own past perturbations), it does not perturb the goal, and it is trained
against one victim (it is not a universal adversary).
"""
from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Composite
from torchrl.envs.transforms import Transform
from torchrl.envs.utils import ExplorationType, set_exploration_type

from .base import DeltaAttack
from .objective import action_divergence
from .perturbation import PerturbationSet

__all__ = ["ADVERSARY_REWARDS", "OUTPUT_MAPS", "AdversaryMDP", "AdversaryReward", "LearnedAttack",
           "adversary_delta", "director_delta", "load_adversary"]

ADVERSARY_REWARDS = ("failure", "distance", "divergence")
#: where :class:`AdversaryMDP` passes the step's victim divergence ``f`` from its inverse
#: (action) call to its step (not kept in the env's output)
DIVERGENCE_KEY = "_victim_divergence"
#: how the adversary's output becomes a perturbation (:func:`adversary_delta`)
OUTPUT_MAPS = ("project", "sharpen", "director")


class AdversaryReward(torch.nn.Module):
    """The adversary's reward, with the victim task's :class:`~rgcrl_trl.envs.GoalReward`:

    * ``"failure"`` = ``-victim_reward`` (sparse: 1 off the goal, 0 at it);
    * ``"distance"`` = ``||ag - g|| / threshold`` (shaped by the goal distance);
    * ``"divergence"`` = ``failure + divergence_weight * f``, with ``f`` the victim's Eq. 4
      divergence ``||pi(s||g) - pi(s~||g)||_2`` at the step (shaped by the attack
      objective: dense wherever the perturbation moves the victim's action). It needs ``f``,
      which :class:`AdversaryMDP` computes; the goals alone do not give it, so a replay
      buffer must keep this reward as collected (``make_buffer(..., recompute_rewards=
      False)``), not recompute it.

    ``is_success`` is the victim's (the success flags stay the victim's)."""

    def __init__(self, victim_reward, kind: str = "failure", divergence_weight: float = 10.0):
        super().__init__()
        if kind not in ADVERSARY_REWARDS:
            raise ValueError(f"adversary reward must be one of {ADVERSARY_REWARDS}, got {kind!r}")
        if not (isinstance(divergence_weight, (int, float)) and divergence_weight > 0):
            raise ValueError(f"divergence_weight must be a positive number, got "
                             f"{divergence_weight!r}")
        self.__dict__["victim_reward"] = victim_reward   # stateless; not a submodule
        self.kind = kind
        self.divergence_weight = float(divergence_weight)

    @property
    def needs_divergence(self) -> bool:
        return self.kind == "divergence"

    def is_success(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor) -> torch.Tensor:
        return self.victim_reward.is_success(achieved_goal, desired_goal)

    def forward(self, achieved_goal: torch.Tensor, desired_goal: torch.Tensor,
                divergence: torch.Tensor | None = None) -> torch.Tensor:
        if self.kind == "distance":
            return (self.victim_reward.distance(achieved_goal, desired_goal)
                    / self.victim_reward.distance_threshold)
        failure = -self.victim_reward(achieved_goal, desired_goal)
        if self.kind == "failure":
            return failure
        if divergence is None:
            raise ValueError("the 'divergence' adversary reward needs the victim's divergence f "
                             "of the step (AdversaryMDP computes it); it cannot be recomputed "
                             "from the goals")
        return failure + self.divergence_weight * divergence.reshape(failure.shape).to(failure.dtype)


def adversary_delta(u: torch.Tensor, perturbation: PerturbationSet, dims,
                    output_map: str = "project", sharpness: float = 8.0) -> torch.Tensor:
    """``Delta - Delta_bar`` of an adversary output ``u in [-1, 1]^(2d)``, always feasible.

    * ``"project"``: every ball's block scaled by its radius, then projected onto the ball.
      A vertex (the maximiser of a locally linear ``f``) needs ``u`` to be exactly one-hot,
      so a TD3 adversary with exploration noise mostly plays diffuse perturbations.
    * ``"sharpen"``: on the ball's surface, the radius shared out in proportion to
      ``|u_i|^p`` (``p = sharpness``), with the signs of ``u``: one coordinate a little
      larger than the others takes most of the budget (``p = 8``: ``u = (1, 0.5, ..., 0.5)``
      puts 94 % of a Push ball on the first coordinate), so vertices are easy to reach; the
      map is smooth away from ``u = 0`` (``u = 0`` maps to 0).
    """
    if output_map not in OUTPUT_MAPS:
        raise ValueError(f"output_map must be one of {OUTPUT_MAPS}, got {output_map!r}")
    if output_map == "director":
        raise ValueError("output_map='director' needs the victim: use director_delta")
    radius = perturbation.radius_vector(dims, device=u.device, dtype=u.dtype)
    if output_map == "project":
        return perturbation.project(u * radius, dims)
    w = u.abs().pow(sharpness)
    share = w / perturbation.block_expand(perturbation.block_sum(w, dims), dims).clamp_min(
        torch.finfo(u.dtype).tiny)
    return share * radius * torch.sign(u)


def director_delta(victim_action, obs: dict, u: torch.Tensor, perturbation: PerturbationSet,
                   dims) -> torch.Tensor:
    """PA-AD's actor (Sun et al. 2022) for a director output ``u in [-1, 1]^A``, a direction
    in the victim's action space: the vertex of the L1 balls that moves the victim's action
    furthest along ``u``, to first order, ``argmax_Delta <u, J Delta>`` with ``J`` the
    victim's Jacobian at ``Delta = 0`` (one forward and one backward of the victim;
    :meth:`PerturbationSet.vertex_oracle` is the exact linear maximiser over each ball).

    ``victim_action(perturbed_obs) -> action`` is the differentiable victim on a perturbed
    observation dict; ``obs`` the clean observations; the result is feasible.
    """
    n = u.reshape(-1, u.shape[-1]).shape[0]
    lead = u.shape[:-1]
    flat_obs = {k: v.reshape(n, v.shape[-1]) for k, v in obs.items()}
    with torch.enable_grad():
        delta = perturbation.zeros(n, dims, device=u.device, dtype=u.dtype).requires_grad_(True)
        action = victim_action({k: v.reshape(*lead, v.shape[-1]) for k, v in
                                perturbation.apply(flat_obs, delta, dims).items()})
        (grad,) = torch.autograd.grad((action.reshape(n, -1) * u.reshape(n, -1).detach()).sum(),
                                      delta)
    return perturbation.vertex_oracle(grad, dims).reshape(*lead, -1)


class AdversaryMDP(Transform):
    """The adversary's MDP around ``env``: action ``u``, the victim acting on ``s~``.

    Args:
        victim: the frozen victim policy (reads ``obs_key`` and the goal, writes
            ``action``); it is run deterministically and without gradients.
        perturbation: the :class:`PerturbationSet` (budgets) of the adversary.
        obs_key: the observation the adversary perturbs (default ``"observation"``).
        reward_fn: an :class:`AdversaryReward`; default ``None``: the negated env reward
            (the ``"failure"`` reward of a panda-gym task).
        output_map, sharpness: how ``u`` becomes ``Delta`` (:func:`adversary_delta`).

    The transformed env's ``action`` is the adversary's ``u`` (``Bounded(-1, 1)`` of size
    ``2 * d``). ``victim=None`` builds the specs only (to load a trained adversary).
    """

    def __init__(self, victim, perturbation: PerturbationSet, *, obs_key: NestedKey = "observation",
                 reward_fn: AdversaryReward | None = None, output_map: str = "project",
                 sharpness: float = 8.0):
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=["action"], out_keys_inv=["action"])
        _check_map(output_map, sharpness)
        self.output_map, self.sharpness = output_map, float(sharpness)
        self.__dict__["victim"] = victim          # frozen; not a submodule (no parameters here)
        self.perturbation = perturbation
        self.obs_key = obs_key
        self.__dict__["reward_fn"] = reward_fn

    def _dims(self, obs: torch.Tensor) -> tuple[int]:
        return (obs.shape[-1],)

    def transform_action_spec(self, action_spec):
        if self.parent is None:
            raise RuntimeError("AdversaryMDP must be appended to a TransformedEnv")
        d = self.parent.observation_spec[self.obs_key].shape[-1]
        size = self.perturbation.size((d,))
        composite = isinstance(action_spec, Composite)
        leaf = action_spec["action"] if composite else action_spec
        if self.output_map == "director":     # u is a direction in the victim's action space
            size = leaf.shape[-1]
        u_spec = Bounded(-1.0, 1.0, shape=(*leaf.shape[:-1], size), dtype=leaf.dtype,
                         device=leaf.device)
        if not composite:
            return u_spec
        action_spec = action_spec.clone()
        action_spec["action"] = u_spec
        return action_spec

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        u = tensordict.get("action")
        obs = tensordict.get(self.obs_key)
        dims = self._dims(obs)
        if self.output_map == "director":
            delta = director_delta(self._victim_action(tensordict), {self.obs_key: obs},
                                   u.clamp(-1, 1), self.perturbation, dims)
        else:
            delta = adversary_delta(u.clamp(-1, 1), self.perturbation, dims, self.output_map,
                                    self.sharpness)
        perturbed = self.perturbation.apply({self.obs_key: obs}, delta, dims)[self.obs_key]
        victim_in = tensordict.select(*self.victim.in_keys, strict=False).clone(False)
        victim_in.set(self.obs_key, perturbed)
        needs_f = self.reward_fn is not None and self.reward_fn.needs_divergence
        if needs_f:   # clean and perturbed in one victim call
            clean_in = tensordict.select(*self.victim.in_keys, strict=False).clone(False)
            victim_in = torch.stack([victim_in, clean_in], 0)
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            action = self.victim(victim_in).get("action")
        tensordict = tensordict.clone(False)
        if needs_f:
            action, clean_action = action.unbind(0)
            tensordict.set(DIVERGENCE_KEY, action_divergence(clean_action, action))
        tensordict.set("action", action)
        return tensordict

    def _victim_action(self, tensordict: TensorDictBase):
        """The differentiable victim on a perturbed observation (for the director map)."""
        base = tensordict.select(*self.victim.in_keys, strict=False)

        def action(perturbed: dict) -> torch.Tensor:
            td = base.clone(False)
            td.set(self.obs_key, perturbed[self.obs_key])
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                return self.victim(td).get("action")
        return action

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get("reward")
        if self.reward_fn is None:
            next_tensordict.set("reward", -reward)                      # the victim's failure
        else:
            extra = ((tensordict.get(DIVERGENCE_KEY),) if self.reward_fn.needs_divergence else ())
            next_tensordict.set("reward", self.reward_fn(
                next_tensordict.get("achieved_goal"),
                next_tensordict.get("desired_goal"), *extra).to(reward.dtype))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


class LearnedAttack(DeltaAttack):
    """A trained adversary policy as an attack: ``Delta - Delta_bar = project(r * nu(s||g))``.

    Args:
        policy: the victim (for ``f``, Eq. 4, and the interface of every attack).
        adversary: the adversary's actor (reads the clean observation and the goal, writes
            ``action`` = ``u``).
        delta_m, delta_a / perturbation, keys: as :class:`DeltaAttack` (one key only).
        output_map, sharpness: the map the adversary was trained with (its config's
            ``adversary.output_map``; :func:`adversary_delta`).
    """

    def __init__(self, policy, adversary, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 output_map: str = "project", sharpness: float = 8.0, **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
        _check_map(output_map, sharpness)
        self.output_map, self.sharpness = output_map, float(sharpness)
        if len(self.perturbation.keys) != 1:
            raise ValueError("LearnedAttack perturbs one observation key")
        self.__dict__["adversary"] = adversary

    def _search(self, flat, obs, clean_action, dims) -> torch.Tensor:
        key = self.perturbation.keys[0]
        td = TensorDict({k: flat.get(k) for k in self.adversary.in_keys}, flat.batch_size)
        td.set(key, obs[key])
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            u = self.adversary(td).get("action")
        if self.output_map == "director":
            return director_delta(lambda perturbed: self.objective.action(flat, perturbed),
                                  obs, u.clamp(-1, 1), self.perturbation, dims)
        return adversary_delta(u.clamp(-1, 1), self.perturbation, dims, self.output_map,
                               self.sharpness)


def _check_map(output_map: str, sharpness: float) -> None:
    if output_map not in OUTPUT_MAPS:
        raise ValueError(f"output_map must be one of {OUTPUT_MAPS}, got {output_map!r}")
    if not (isinstance(sharpness, (int, float)) and 1 <= sharpness <= 64):
        raise ValueError(f"sharpness must be a number in [1, 64], got {sharpness!r}")


def adversary_map(cfg) -> dict:
    """``{"output_map", "sharpness"}`` of an adversary config (checkpoints saved before the
    field existed used ``"project"``)."""
    adv = cfg["adversary"]
    return {"output_map": adv.get("output_map", "project"),
            "sharpness": float(adv.get("sharpness", 8.0))}


def load_adversary(path):
    """``(adversary actor, config)`` of a ``recipes/adversary.py`` run's ``checkpoint.pt`` (or
    ``state.pt``), read with ``weights_only=True``."""
    from torchrl.envs import TransformedEnv

    from rgcrl_trl.policy_loading import load_policy, load_policy_weights
    from rgcrl_trl.envs import make_env

    cfg = load_policy_weights(path)["config"]
    if "adversary" not in cfg:
        raise ValueError(f"{str(path)!r} is not a learned adversary (a checkpoint of "
                         f"recipes/adversary.py)")
    scale = float(cfg["adversary"]["budget_scale"])
    P = PerturbationSet(cfg["attack"]["delta_m"] * scale, cfg["attack"]["delta_a"] * scale)
    env = TransformedEnv(make_env(cfg["env"]["task"], max_episode_steps=cfg["env"]["episode_steps"]),
                         AdversaryMDP(None, P, **adversary_map(cfg)))
    actor, _, cfg = load_policy(path, env)
    return actor, cfg
