"""Common machinery of every observation attack: the loss-side TensorDict face.

An attack is a :class:`tensordict.nn.TensorDictModuleBase`. ``attack(td)`` reads the perturbed
key(s) (default ``observation``) and the policy's other inputs (the goal), and writes the
perturbed observation under its own key (default ``observation_perturbed``); the clean entry
stays. ``attack.perturb(td)`` returns the perturbed values without writing anything. The env
face is :class:`rgcrl_trl.attacks.transform.ObservationAttack`.

Every call flattens the tensordict to ``N`` samples (any leading shape works: a sampled batch
``[B]``, episodes ``[B, T]``, a single env step ``[]``), runs the attack on detached copies of
the data, and reshapes back. Gradients are taken w.r.t. the perturbation only
(``torch.autograd.grad``), inside ``torch.enable_grad()`` (and outside inference mode), so an
attack works inside a collector's ``torch.no_grad()`` and never writes the policy's ``.grad``
nor changes its parameters. The policy (and critic, normaliser) are held without being
registered as submodules: an attack has no parameters and its ``state_dict`` is empty.

Randomness comes from one ``torch.Generator`` per attack (``generator=`` or ``seed=``; without
either, the generator is seeded once from torch's global RNG at construction, so
``torch.manual_seed`` makes a script repeat).

Every input entry must be finite: inf or nan raises ``ValueError`` naming the key.

What this does not do: it does not perturb the goal or the action, and it does not keep
gradients w.r.t. the data (the output is detached).
"""
from __future__ import annotations

import contextlib
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.envs.utils import ExplorationType

from rgcrl_trl.safety import check_finite

from .objective import PolicyDivergence
from .perturbation import PerturbationSet

__all__ = ["Attack", "DeltaAttack", "make_generator", "suffix_key"]


def make_generator(seed: int | None = None, generator: torch.Generator | None = None,
                   device=None) -> torch.Generator:
    """The attack's generator: ``generator`` itself, a new one seeded with ``seed``, or one
    seeded from torch's global RNG (so ``torch.manual_seed`` governs it)."""
    if generator is not None:
        if seed is not None:
            raise ValueError("pass seed or generator, not both")
        return generator
    g = torch.Generator(device=device if device is not None else "cpu")
    if seed is None:
        seed = int(torch.randint(0, 2**62, (), dtype=torch.int64))
    g.manual_seed(int(seed))
    return g


def suffix_key(key: NestedKey, suffix: str) -> NestedKey:
    """``"observation" -> "observation_perturbed"``; nested keys suffix their last element."""
    key = unravel_key(key)
    if isinstance(key, str):
        return key + suffix
    return (*key[:-1], key[-1] + suffix)


def _as_key_list(keys) -> list[NestedKey]:
    if isinstance(keys, (str, tuple)):
        keys = [keys]
    return [unravel_key(k) for k in keys]


@contextlib.contextmanager
def grad_enabled():
    """Autograd on, even under ``torch.no_grad()`` or ``torch.inference_mode()``."""
    with contextlib.ExitStack() as stack:
        if torch.is_inference_mode_enabled():
            stack.enter_context(torch.inference_mode(False))
        stack.enter_context(torch.enable_grad())
        yield


class Attack(TensorDictModuleBase):
    """Base class: loss-side face of an observation attack (see the module docstring).

    Args:
        policy: TensorDict policy ``pi(s||g)`` (reads the attacked key(s) and the goal,
            writes ``action_key``); held, not registered.
        keys: the observation key(s) perturbed (default ``"observation"``).
        out_keys: where :meth:`forward` writes the perturbed values (default
            ``<key>_perturbed``). Pass ``out_keys=keys`` to overwrite in place.
        delta_key: if set, :meth:`forward` also writes ``last_delta`` (``Delta* - Delta_bar``)
            there (attacks in the ``Delta`` set only).
        action_key: the policy's action entry.
        seed / generator: source of randomness (see the module docstring).
        exploration_type: exploration mode of the policy calls (deterministic by default).

    Subclasses implement :meth:`_attack` on a flat ``[N]`` tensordict of detached data.
    """

    def __init__(self, policy: TensorDictModuleBase, *, keys="observation", out_keys=None,
                 delta_key: NestedKey | None = None,
                 action_key: NestedKey = "action", seed: int | None = None,
                 generator: torch.Generator | None = None,
                 exploration_type: ExplorationType = ExplorationType.DETERMINISTIC):
        super().__init__()
        if not TensorDictModuleBase.is_tdmodule_compatible(policy):
            raise TypeError(f"policy must be a TensorDict module with in_keys/out_keys, "
                            f"got {type(policy).__name__}")
        self.__dict__["policy"] = policy  # held, not a submodule (no parameters of our own)
        self.objective = PolicyDivergence(policy, action_key, exploration_type)
        self.obs_keys = _as_key_list(keys)
        policy_in = [unravel_key(k) for k in policy.in_keys]
        missing = [k for k in self.obs_keys if k not in policy_in]
        if missing:
            raise ValueError(f"the policy does not read the attacked key(s) {missing}; "
                             f"its in_keys are {policy_in}")
        out_keys = [suffix_key(k, "_perturbed") for k in self.obs_keys] if out_keys is None \
            else _as_key_list(out_keys)
        if len(out_keys) != len(self.obs_keys):
            raise ValueError(f"out_keys {out_keys} must match the attacked keys {self.obs_keys}")
        self.in_keys = list(dict.fromkeys(policy_in + self.obs_keys))
        self.delta_key = None if delta_key is None else unravel_key(delta_key)
        self.out_keys = out_keys + ([] if self.delta_key is None else [self.delta_key])
        self.action_key = unravel_key(action_key)
        self.__dict__["generator"] = make_generator(seed, generator)
        self.last_delta: torch.Tensor | None = None

    # ------------------------------------------------------------------ public API
    #: False for attacks that never need pi(s||g) (noise, the critic attack): it is not computed.
    needs_clean_action: bool = True

    @property
    def policy_in_keys(self) -> list[NestedKey]:
        return self.objective.in_keys

    @property
    def n_policy_calls(self) -> int:
        """Batched policy evaluations so far, this attack's and its sub-attacks'."""
        return self.objective.n_policy_calls + sum(
            m.n_policy_calls for m in self.children() if isinstance(m, Attack))

    def perturb(self, tensordict: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        """Perturbed value of every attacked key (same shapes); ``tensordict`` is unchanged."""
        flat, lead, dims = self._flatten(tensordict)
        with grad_enabled():
            flat = flat.apply(lambda x: x.detach().clone())
            clean_action = None
            if self.needs_clean_action:
                with torch.no_grad():
                    clean_action = self.objective.action(flat).detach()
            out = self._attack(flat, clean_action, dims)
        out = {k: v.detach().reshape(*lead, v.shape[-1]) for k, v in out.items()}
        if self.last_delta is not None:
            self.last_delta = self.last_delta.detach().reshape(*lead, self.last_delta.shape[-1])
        return out

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        perturbed = self.perturb(tensordict)
        for key, out_key in zip(self.obs_keys, self.out_keys):
            tensordict.set(out_key, perturbed[key])
        if self.delta_key is not None:
            if self.last_delta is None:
                raise RuntimeError(f"{type(self).__name__} does not produce a Delta; "
                                   f"delta_key must be None")
            tensordict.set(self.delta_key, self.last_delta)
        return tensordict

    def divergence(self, tensordict: TensorDictBase,
                   perturbed: dict[NestedKey, torch.Tensor] | None = None) -> torch.Tensor:
        """Eq. 4 for ``perturbed`` (default: a fresh :meth:`perturb`), leading shape."""
        if perturbed is None:
            perturbed = self.perturb(tensordict)
        with torch.no_grad():
            return self.objective(tensordict, perturbed)

    # ------------------------------------------------------------------ internals
    def _flatten(self, tensordict: TensorDictBase):
        first = tensordict.get(self.obs_keys[0])
        lead = first.shape[:-1]
        n = int(torch.Size(lead).numel())
        data = {}
        for key in self.in_keys:
            value = tensordict.get(key)
            if value.shape[:-1] != lead:
                raise ValueError(f"entry {key!r} has shape {tuple(value.shape)}; every input of "
                                 f"the attack must have leading shape {tuple(lead)} and one "
                                 f"feature dimension")
            data[key] = value.reshape(n, value.shape[-1])
        check_finite(data, type(self).__name__)
        flat = TensorDict(data, batch_size=[n], device=first.device)
        dims = tuple(int(tensordict.get(k).shape[-1]) for k in self.obs_keys)
        return flat, lead, dims

    def _obs(self, flat: TensorDictBase) -> dict[NestedKey, torch.Tensor]:
        return {k: flat.get(k) for k in self.obs_keys}

    def _attack(self, flat: TensorDictBase, clean_action: torch.Tensor,
                dims: Sequence[int]) -> dict[NestedKey, torch.Tensor]:
        raise NotImplementedError


class DeltaAttack(Attack):
    """An attack that searches ``Delta`` in a :class:`PerturbationSet` (Eq. 4-5).

    Args:
        delta_m, delta_a: the budgets of Eq. 5 (raw units, per sample, L1 over features).
        perturbation: a ready :class:`PerturbationSet` instead of ``delta_m``/``delta_a``/
            ``keys``.
        See :class:`Attack` for the rest.

    After each call ``last_delta`` holds the chosen ``Delta - Delta_bar`` (leading shape +
    ``(2 * sum(d_k),)``, layout of :meth:`PerturbationSet.blocks`). Zero budgets short-cut
    to the identity (no policy call).
    """

    def __init__(self, policy, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 keys="observation", perturbation: PerturbationSet | None = None, **kwargs):
        if perturbation is None:
            perturbation = PerturbationSet(delta_m, delta_a, keys=keys)
        super().__init__(policy, keys=perturbation.keys, **kwargs)
        self.perturbation = perturbation

    def _attack(self, flat, clean_action, dims):
        obs = self._obs(flat)
        P = self.perturbation
        if P.is_zero:
            delta = P.zeros(flat.shape[0], dims, device=flat.device)
            self.last_delta = delta
            return {k: v.clone() for k, v in obs.items()}
        if clean_action is None and self.needs_clean_action:   # e.g. a member of MixedAttack
            with torch.no_grad():
                clean_action = self.objective.action(flat).detach()
        delta = self._search(flat, obs, clean_action, dims)
        self.last_delta = delta
        return P.apply(obs, delta, dims)

    def _f(self, flat, obs, delta, dims, clean_action) -> torch.Tensor:
        """``f(Delta)`` per sample (differentiable w.r.t. ``delta``)."""
        return self.objective(flat, self.perturbation.apply(obs, delta, dims), clean_action)

    def _search(self, flat, obs, clean_action, dims) -> torch.Tensor:
        """Return a feasible ``delta`` of shape ``(N, size)``."""
        raise NotImplementedError

    def extra_repr(self) -> str:
        return f"{self.perturbation}"
