"""The env face of an attack: the agent observes ``s~`` at every step (paper, Fig. 4).

``TransformedEnv(env, ObservationAttack(attack))`` replaces the attacked observation key(s)
of every reset and step output by the attack's perturbation of it, computed against the
attack's policy and the output's goal, and keeps the clean value under ``<key>_clean``
(``observation_clean``) so an evaluator can compute ``f`` (Eq. 4) or anything else on the
true state. With ``divergence_key`` set it also writes ``f`` itself (shape ``(1,)``) for the
perturbation it applied.

The policy is held as ``self.__dict__["policy"]`` (as torchrl's ``ConditionalPolicySwitch``
does), so it is not a submodule of the transform or of the env: no duplicated parameters,
nothing of it in the env's ``state_dict``, and ``env.to(device)`` does not move it.

Example:
    >>> from torchrl.envs import TransformedEnv
    >>> from torchrl.envs.utils import check_env_specs
    >>> from rgcrl_trl.envs import make_env
    >>> from rgcrl_trl.models import make_actor_critic
    >>> from rgcrl_trl.attacks import make_attack, ObservationAttack
    >>> base = make_env("Reach", seed=0)
    >>> actor, critic, normalizer = make_actor_critic(base)
    >>> env = TransformedEnv(base, ObservationAttack(make_attack("mixed", actor, seed=0)))
    >>> check_env_specs(env)  # doctest: +SKIP
    >>> rollout = env.rollout(50, actor)  # actor sees s~; rollout["observation_clean"] is s

What it does not do: it does not attack the goal, the reward or ``achieved_goal`` (the env's
own reward and success stay those of the true state), and it must sit on the outer
``TransformedEnv``, not inside ``ParallelEnv`` workers (the policy is not sent to them). Put
it after any transform that produces the keys the policy reads.
"""
from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.data import Unbounded
from torchrl.envs.transforms import Transform

from .base import Attack, _as_key_list, suffix_key

__all__ = ["ObservationAttack"]


class ObservationAttack(Transform):
    """Env transform showing the agent the attack's perturbed observation.

    Args:
        attack: any :class:`~rgcrl_trl.attacks.base.Attack` (its policy and keys are used).
        clean_keys: where the clean values are kept (default ``<key>_clean``).
        divergence_key: if set, where ``f`` of the applied perturbation is written.
    """

    def __init__(self, attack: Attack, *, clean_keys=None, divergence_key: NestedKey | None = None):
        if not isinstance(attack, Attack):
            raise TypeError(f"attack must be an rgcrl_trl Attack, got {type(attack).__name__}")
        keys = list(attack.obs_keys)
        clean = [suffix_key(k, "_clean") for k in keys] if clean_keys is None \
            else _as_key_list(clean_keys)
        if len(clean) != len(keys):
            raise ValueError(f"clean_keys {clean} must match the attacked keys {keys}")
        self._div_key = None if divergence_key is None else unravel_key(divergence_key)
        extra = [] if self._div_key is None else [self._div_key]
        super().__init__(in_keys=keys, out_keys=[*keys, *clean, *extra])
        self.clean_keys = clean
        self.__dict__["attack"] = attack        # held, not registered
        self.__dict__["policy"] = attack.policy  # as torchrl's ConditionalPolicySwitch

    def _perturb_td(self, td: TensorDictBase) -> TensorDictBase:
        perturbed = self.attack.perturb(td)
        if self._div_key is not None:
            f = self.attack.divergence(td, perturbed)
            td.set(self._div_key, f.unsqueeze(-1))
        for key, clean_key in zip(self.in_keys, self.clean_keys):
            td.set(clean_key, td.get(key).clone())
            td.set(key, perturbed[key].to(td.get(key).dtype))
        return td

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._perturb_td(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
               ) -> TensorDictBase:
        return self._perturb_td(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use (e.g. on stored data): same as in the env."""
        return self._perturb_td(tensordict)

    def transform_observation_spec(self, observation_spec):
        observation_spec = observation_spec.clone()
        for key, clean_key in zip(self.in_keys, self.clean_keys):
            observation_spec[clean_key] = observation_spec[key].clone()
        if self._div_key is not None:
            ref = observation_spec[self.in_keys[0]]
            observation_spec[self._div_key] = Unbounded(
                shape=(*ref.shape[:-1], 1), dtype=ref.dtype, device=ref.device)
        return observation_spec

    def __repr__(self) -> str:
        return (f"{type(self).__name__}(attack={type(self.attack).__name__}, keys={self.in_keys}, "
                f"clean_keys={self.clean_keys})")
