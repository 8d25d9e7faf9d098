"""Observation attacks of RGCRL (paper, Sec. III-A) and the robust-RL attack zoo.

* :mod:`.perturbation`: ``Delta = [Delta^m, Delta^a]``, ``s~ = Delta^m s + Delta^a``, the L1
  budgets of Eq. 5 and an exact L1-ball projection.
* :mod:`.objective`: ``f`` of Eq. 4, ``||pi(s||g) - pi(s~||g)||_2``.
* :mod:`.whitebox` (Eq. 5-9), :mod:`.blackbox` (Algorithm 1), :mod:`.mixed` (Eq. 3).
* :mod:`.strongest`: per state, the best of a pool (white-box, vertex, PGD, random and
  random-vertex search, black-box): the attack robustness is claimed against.
* :mod:`.vertex`: every vertex of the budget, the exact optimum for a locally linear policy
  (the reference of ``docs/attacks.md``).
* zoo: :mod:`.noise` (uniform / Gaussian), :mod:`.pgd` (L-inf, normalised units),
  :mod:`.critic` (Pattanaik et al. 2018, for RDDPG-HER).
* faces: every attack is a loss-side ``TensorDictModuleBase`` writing
  ``observation_perturbed``; :class:`ObservationAttack` is the env ``Transform``.
* :func:`make_attack` builds any of them by name; :mod:`.measure` times them.

See ``docs/attacks.md`` for the design choices and their defaults.
"""
from .base import Attack, DeltaAttack
from .blackbox import BlackBoxAttack
from .critic import CriticAttack
from .factory import ATTACKS, make_attack
from .mixed import MixedAttack
from .noise import GaussianAttack, RandomAttack
from .objective import PolicyDivergence
from .perturbation import PerturbationSet, project_l1_ball, sample_l1_ball
from .pgd import PGDAttack
from .strongest import StrongestAttack
from .transform import ObservationAttack
from .vertex import VertexAttack
from .whitebox import WhiteBoxAttack

__all__ = [
    "ATTACKS",
    "Attack",
    "BlackBoxAttack",
    "CriticAttack",
    "DeltaAttack",
    "GaussianAttack",
    "MixedAttack",
    "ObservationAttack",
    "PGDAttack",
    "PerturbationSet",
    "PolicyDivergence",
    "RandomAttack",
    "StrongestAttack",
    "VertexAttack",
    "WhiteBoxAttack",
    "make_attack",
    "project_l1_ball",
    "sample_l1_ball",
]
