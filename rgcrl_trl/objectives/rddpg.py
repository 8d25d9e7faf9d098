"""RDDPG's adversarial training batches (Pattanaik et al. 2018, the paper's baseline [32]).

RDDPG-HER is DDPG (TorchRL's ``DDPGLoss``) + HER, trained on observations perturbed by the
critic-guided attack of Pattanaik et al. (:class:`rgcrl_trl.attacks.CriticAttack`):

    s~ = Delta^m * s + Delta^a,   Delta = argmin_{Delta in Eq. 5's set}  Q(s, pi(s~ || g), g)

:class:`AdversarialObservations` is a ``process_optim_batch`` hook: on each sampled,
HER-relabelled batch it picks ``round(adv_prob * B)`` transitions uniformly at random
(without replacement), runs the attack on those only, and overwrites their ``observation``
with ``s~``; the other transitions, and every other key (``("next", "observation")``, goal,
action, reward), are left untouched. The loss then trains both the critic
``Q(s~, a, g) -> r + gamma Q'(s', pi'(s'||g), g)`` and the actor ``max Q(s~, pi(s~||g), g)``
on the perturbed observations: the agent learns to act well from what an adversary shows it.

The paper does not say how often adversarial observations are used nor how many attack steps
are taken: both are arguments here (``adv_prob``; the attack's ``steps``) and config values of
``recipes/config_rddpg_her.yaml``. The attack reads the *current* critic and actor (pass the
modules given to ``DDPGLoss``: they share their parameters with the loss) and, like every
attack of :mod:`rgcrl_trl.attacks`, differentiates w.r.t. ``Delta`` only, so no gradient
reaches the networks' parameters and the written observation is detached.

What it does not do: it does not perturb ``("next", "observation")`` (the bootstrap target
uses the clean next state), it does not relabel anything, and it does not sample the share
per transition (exactly ``round(adv_prob * B)`` are attacked, so the cost per step is fixed).

Example:
    >>> attack = make_attack("critic", actor, critic=critic, delta_m=0.002, delta_a=0.002, steps=5)
    >>> adversarial = AdversarialObservations(attack, adv_prob=0.5, seed=0)
    >>> batch = adversarial(buffer.sample())   # half of the observations are now s~
"""
from __future__ import annotations

from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey, unravel_key
from torchrl.trainers import TrainerHookBase

__all__ = ["AdversarialObservations"]


class AdversarialObservations(TrainerHookBase):
    """Replaces the observation of a random share ``adv_prob`` of a batch by the attacked one.

    Args:
        attack: an observation attack of :mod:`rgcrl_trl.attacks` (RDDPG: ``"critic"``);
            its ``perturb`` must return the perturbed ``obs_key``.
        adv_prob: share of each batch that is attacked, in ``[0, 1]``.
        obs_key: the observation entry overwritten (default ``"observation"``).
        seed: seeds the choice of the attacked transitions (own ``torch.Generator``).

    After each call ``last_index`` holds the attacked positions of the (flattened) batch.
    """

    def __init__(self, attack, adv_prob: float = 0.5, *, obs_key: NestedKey = "observation",
                 seed: int | None = None):
        if not (isinstance(adv_prob, (int, float)) and 0.0 <= adv_prob <= 1.0):
            raise ValueError(f"adv_prob must be a number in [0, 1], got {adv_prob!r}")
        self.attack, self.adv_prob = attack, float(adv_prob)
        self.obs_key = unravel_key(obs_key)
        self.generator = torch.Generator()
        self.generator.manual_seed(int(torch.randint(0, 2**62, ())) if seed is None else seed)
        self.last_index = torch.zeros(0, dtype=torch.long)

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        flat = batch.reshape(-1)
        n = flat.shape[0]
        k = round(self.adv_prob * n)
        self.last_index = torch.randperm(n, generator=self.generator)[:k].to(flat.device)
        if k == 0:
            return batch
        chosen = flat.select(*self.attack.in_keys)[self.last_index]
        perturbed = self.attack.perturb(chosen)[self.obs_key]
        obs = flat.get(self.obs_key).clone()
        obs[self.last_index] = perturbed
        flat.set(self.obs_key, obs)
        return flat.reshape(batch.shape)

    def state_dict(self) -> dict[str, Any]:
        return {"generator": self.generator.get_state()}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.generator.set_state(state_dict["generator"])
