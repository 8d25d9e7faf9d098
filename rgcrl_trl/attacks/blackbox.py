"""Black-box attack with Bayesian optimisation (paper, Sec. III-A-1, Algorithm 1).

For every state of a batch, maximise ``f(Delta, s, g, pi)`` (Eq. 4) over the budget of Eq. 5 by
querying the policy only (never its gradients). :meth:`BlackBoxAttack._search` is Algorithm 1,
once, for every surrogate::

    for i = 1..I:
        Delta_i = argmax_Delta UCB(Delta | M_{1:i-1}),  UCB = mu + sqrt(beta) sigma   (line 2)
        f_i = f(Delta_i, s, g, pi)                                                   (line 3)
        M_{1:i} = M_{1:i-1} + (Delta_i, f_i)                                          (line 4)
        condition the GP on M_{1:i}                                                   (line 5)

where ``mu`` and ``sigma^2`` are the exact GP posterior mean and marginal variance
(:class:`_ExactGP`: ``K = k(X, X) + noise I``, ``mu(c) = k(c, X) K^-1 y``,
``sigma^2(c) = k(c, c) - k(c, X) K^-1 k(X, c)``). The attack returns the best probe in ``M``,
which is feasible because every probe is drawn inside the budget.

Choices (the paper gives none of them; defaults in brackets):

* Batching: one independent GP per state, all batched over ``N``; each iteration probes one
  new ``Delta`` per state, so one iteration costs one batched policy call for the whole
  batch. Chosen over a single GP on ``(s, Delta)`` because ``f`` of different states are
  different functions and the per-state GPs are exact, small (``<= I`` points) and
  embarrassingly parallel.
* Budget of queries [``iterations=10``]: ``I`` policy queries per state in total, of which
  the first ``n_init`` [2] are drawn from the candidates' distribution (with an empty memory
  the UCB of the prior is constant, so its argmax is arbitrary). ``1`` more batched call
  gives ``pi(s||g)``.
* Surrogate [Matern-5/2, zero mean, fixed hyperparameters]: inputs are the deviation from
  ``Delta_bar`` divided by the budget of its block (each ball becomes the unit L1 ball),
  outputs are standardised per state; lengthscale = ``lengthscale`` [1.0] x the median
  pairwise distance of draws from the candidate distribution, outputscale 1, noise variance
  1e-3. Three surrogates plug into the same loop (:meth:`BlackBoxAttack.make_surrogate`):
  :class:`_MaternGP` (default, ``surrogate="closed_form"``), the kernel in closed form;
  :class:`_FittedGP` (``fit_steps > 0``), a batch-mode gpytorch ``ExactGP`` whose
  hyper-parameters start at the fixed ones and take ``fit_steps`` Adam steps on the summed
  marginal likelihood at every update; and
  :class:`~rgcrl_trl.attacks.surrogate.BotorchSurrogate` (``surrogate="botorch"``), a botorch
  ``SingleTaskGP`` of the same kernel and hyper-parameters with a botorch acquisition
  function on it (``acquisition``; default ``UpperConfidenceBound(beta)``, which picks what
  the default picks). Fitting is off by default [0]: with ``<= I`` points per GP it is
  poorly determined and it dominates the cost. The first two evaluate the UCB from the
  marginal variance (tested equal to gpytorch's own q=1 posterior); gpytorch's ``model(x)``
  builds the joint ``C x C`` test covariance. The botorch path costs several times the
  default (``benchmarks/bench_blackbox_botorch.py``, ``docs/attacks.md``).
* Acquisition [``beta=2.0``]: ``UCB(Delta) = mu(Delta) + sqrt(beta) sigma(Delta)`` (botorch's
  ``UpperConfidenceBound`` definition, so ``beta`` maps one to one), maximised over a fresh
  candidate set per iteration [``n_candidates=16``]. By default every candidate is a random
  **vertex** of the budget (``vertex_frac`` [1.0]; the whole budget of each ball on one
  coordinate), one set shared by all states: the optimum of a locally linear ``f`` is a
  vertex, and uniform points of a high-dimensional L1 ball are far from all of them.
  ``vertex_frac < 1`` adds uniform draws inside the budget (shared), ``local_frac`` [0.0]
  per-state draws around the incumbent (uniform in an L1 ball of ``local_radius`` [0.25] of
  the budget, projected back). Candidates already probed (posterior variance below twice
  the noise; for the botorch surrogate, equal to a probe) are skipped. Strength
  and cost of these choices: ``docs/attacks.md`` (frontier).
* Search space: everything is drawn in the unit-ball coordinates the GP reads, so
  candidates are never rescaled; only the probe sent to the policy is mapped to the budget.

What it does not do: no gradient-based optimisation of the acquisition (candidate search
only, for every surrogate), no batch (q > 1) acquisition, and no GP shared across states or
calls. With ten queries it is not stronger than random search over the vertices
(``docs/attacks.md``).
"""
from __future__ import annotations

import math

import torch

from .base import DeltaAttack
from .surrogate import (BotorchSurrogate, _BatchGP, _ExactGP, _FittedGP,  # noqa: F401
                        _MaternGP, _matern52_posterior, _standardise)
from .perturbation import project_l1_ball, sample_l1_ball, sample_l1_vertices

__all__ = ["BlackBoxAttack", "SURROGATES"]

#: ``surrogate=`` values: the closed-form GP (default) or botorch's ``SingleTaskGP`` with a
#: botorch acquisition function (:class:`~rgcrl_trl.attacks.surrogate.BotorchSurrogate`).
SURROGATES = ("closed_form", "botorch")


def _median_distance(ball_dims: tuple[int, ...], vertex_frac: float,
                     generator: torch.Generator, n: int = 128) -> float:
    """Median pairwise L2 distance of draws from the candidate distribution: the product of
    unit balls of sizes ``ball_dims``, a share ``vertex_frac`` of the draws at random
    vertices and the rest uniform inside (the candidates of :meth:`BlackBoxAttack._propose`).
    """
    n_v = int(round(vertex_frac * n))
    x = torch.cat([torch.cat([sample_l1_vertices((n_v,), k, 1.0, generator=generator,
                                                 dtype=torch.float64),
                              sample_l1_ball((n - n_v,), k, 1.0, generator=generator,
                                             dtype=torch.float64)], 0)
                   for k in ball_dims], -1)
    dist = torch.cdist(x, x)
    pairs = dist[torch.triu_indices(n, n, 1).unbind()]
    pairs = pairs[pairs > 0]          # repeated vertices (tiny balls) are not a scale
    return float(pairs.median()) if pairs.numel() else 1.0


def _unit_l1_ball_parts(shape, d: int, generator: torch.Generator, device=None):
    """``(e, s)`` with ``e * s`` uniform in the unit L1 ball, ``(*shape, d)``; ``d + 1``
    uniforms per point.

    Same distribution as :func:`~rgcrl_trl.attacks.perturbation.sample_l1_ball` (signed
    exponentials ``e`` over the sum of ``d + 1`` exponentials, ``s = 1 / sum``), with each
    coordinate's sign and magnitude taken from one uniform ``u``: ``v = 2u - 1`` has
    ``sign(v)`` and ``|v|`` independent, ``|v|`` uniform, so ``-log(1 - |v|)`` is Exp(1).
    Kept as two factors so that callers fold the scale into their next operation.
    """
    u = torch.rand(*shape, d + 1, generator=generator, device=generator.device)
    v = u[..., :d].mul(2).sub_(1)
    e = v.abs().clamp_max_(1 - 2.0 ** -24).neg_().log1p_().neg_()        # Exp(1), finite
    denom = e.sum(-1, keepdim=True).sub_(torch.log1p(-u[..., d:]))
    return e.copysign_(v).to(device), denom.reciprocal_().to(device)


def _unit_l1_ball(shape, d: int, generator: torch.Generator, device=None) -> torch.Tensor:
    """``(*shape, d)`` points uniform in the unit L1 ball (:func:`_unit_l1_ball_parts`)."""
    e, s = _unit_l1_ball_parts(shape, d, generator, device)
    return e.mul_(s)


def _pick(parts: list[list[torch.Tensor]], k: int, pick: torch.Tensor, rows: torch.Tensor
          ) -> torch.Tensor:
    """Block ``k`` of candidate ``pick[i]`` of state ``i``, the candidates being the parts
    concatenated in order (a part is ``(c, d)`` shared or ``(N, c, d)`` per state)."""
    out, start = None, 0
    for part in parts:
        c = part[k].shape[-2]
        here = (pick >= start) & (pick < start + c)
        i = (pick - start).clamp(0, c - 1)
        val = part[k][i] if part[k].dim() == 2 else part[k][rows, i]
        out = val if out is None else torch.where(here.unsqueeze(-1), val, out)
        start += c
    return out


# ---------------------------------------------------------------------- the attack
class BlackBoxAttack(DeltaAttack):
    """Algorithm 1, batched over states (see the module docstring for every choice).

    Args:
        policy, delta_m, delta_a: see :class:`~rgcrl_trl.attacks.base.DeltaAttack`.
        iterations: ``I``, policy queries per state (default 10), ``>= n_init``.
        n_init: initial probes drawn from the candidates' distribution (default 2).
        beta: UCB weight (default 2.0).
        n_candidates: candidates per state and iteration (default 16).
        vertex_frac: share of the candidates that are random vertices of the set, shared
            by every state (default 1.0).
        local_frac, local_radius: share and radius (fraction of the budget) of the
            candidates drawn around each state's incumbent (defaults 0.0, 0.25); the rest
            are uniform in the budget, shared by every state.
        lengthscale: kernel lengthscale in units of the median pairwise distance (1.0).
        noise: GP noise variance on the standardised outputs (1e-3).
        fit_steps: Adam steps of marginal-likelihood fitting per update (0: none, the
            closed-form surrogate; see :meth:`make_surrogate`); ``surrogate="closed_form"`` only.
        surrogate: ``"closed_form"`` (default) or ``"botorch"`` (:data:`SURROGATES`).
        acquisition: ``surrogate="botorch"`` only: ``acquisition(model, y)`` returns the
            botorch ``AcquisitionFunction`` maximised at line 2, given the ``SingleTaskGP``
            batched over the states and its ``(N, n)`` standardised outputs; default
            ``UpperConfidenceBound(model, beta=beta)``. Example:
            ``lambda model, y: qLogExpectedImprovement(model, best_f=y.max(-1).values)``.

    After a call ``last_f`` holds the best ``f`` found per state, and ``last_history`` the
    ``(N, I)`` matrix of all probed values.
    """

    def __init__(self, policy, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 iterations: int = 10, n_init: int = 2, beta: float = 2.0,
                 n_candidates: int = 16, vertex_frac: float = 1.0, local_frac: float = 0.0,
                 local_radius: float = 0.25,
                 lengthscale: float = 1.0, noise: float = 1e-3, fit_steps: int = 0,
                 surrogate: str = "closed_form", acquisition=None, **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
        if surrogate not in SURROGATES:
            raise ValueError(f"unknown black-box surrogate {surrogate!r}; valid surrogates are "
                             f"{list(SURROGATES)}")
        if surrogate != "botorch" and acquisition is not None:
            raise ValueError(f"acquisition={acquisition!r} needs surrogate='botorch', got "
                             f"surrogate={surrogate!r}")
        if acquisition is not None and not callable(acquisition):
            raise ValueError(f"acquisition must be a callable (model, y) -> botorch "
                             f"AcquisitionFunction, got {acquisition!r}")
        if surrogate == "botorch" and fit_steps:
            raise ValueError(f"fit_steps={fit_steps!r} applies to surrogate='closed_form' "
                             f"only; the botorch surrogate keeps its hyper-parameters fixed")
        if not (isinstance(n_init, int) and n_init >= 1):
            raise ValueError(f"n_init must be an int >= 1, got {n_init!r}")
        if not (isinstance(iterations, int) and iterations >= n_init):
            raise ValueError(f"iterations must be an int >= n_init={n_init}, got {iterations!r}")
        if not (isinstance(n_candidates, int) and n_candidates >= 1):
            raise ValueError(f"n_candidates must be an int >= 1, got {n_candidates!r}")
        for name, v in (("vertex_frac", vertex_frac), ("local_frac", local_frac)):
            if not 0 <= v <= 1:
                raise ValueError(f"{name} must be in [0, 1], got {v!r}")
        if vertex_frac + local_frac > 1:
            raise ValueError(f"vertex_frac + local_frac must be <= 1, got "
                             f"{vertex_frac!r} + {local_frac!r}")
        for name, v in (("beta", beta), ("local_radius", local_radius),
                        ("lengthscale", lengthscale), ("noise", noise)):
            if not (math.isfinite(float(v)) and float(v) >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if lengthscale <= 0 or noise < 1e-4:
            raise ValueError(f"lengthscale must be > 0 and noise >= 1e-4, got "
                             f"{lengthscale!r}, {noise!r}")
        self.iterations, self.n_init, self.beta = iterations, n_init, float(beta)
        self.n_candidates, self.local_frac = n_candidates, float(local_frac)
        self.vertex_frac = float(vertex_frac)
        self.local_radius, self.lengthscale = float(local_radius), float(lengthscale)
        self.noise, self.fit_steps = float(noise), int(fit_steps)
        self.surrogate, self.acquisition = surrogate, acquisition
        self._median_cache: dict[tuple, float] = {}
        self.last_f: torch.Tensor | None = None
        self.last_history: torch.Tensor | None = None

    # ------------------------------------------------------------------ Algorithm 1
    def _search(self, flat, obs, clean_action, dims):
        P, n, dev = self.perturbation, flat.shape[0], flat.device
        balls = [b for b in P.blocks(dims) if b.radius > 0]   # inactive blocks stay at 0
        ball_dims = tuple(b.stop - b.start for b in balls)
        rows = torch.arange(n, device=dev)
        n_vertex, n_uniform, _ = self._counts()
        share = n_vertex / max(n_vertex + n_uniform, 1)
        gp = self.make_surrogate(n, self.lengthscale * self._median(ball_dims, share), dev)

        def f_of(z):  # z: per active ball, (N, d_b) in the unit ball
            delta = P.zeros(n, dims, device=dev)
            for b, zb in zip(balls, z):
                delta[:, b.start:b.stop] = zb * b.radius
            return self._f(flat, obs, delta, dims, clean_action), delta

        probes, values, deltas = [], [], []       # the memory M (and each probe in raw units)
        with torch.no_grad():
            for i in range(self.iterations):
                if i < self.n_init:               # empty memory: the prior's UCB is constant
                    z = self._initial(n, ball_dims, dev)
                else:
                    parts = self._propose(X, Y.argmax(-1), rows)
                    acq = torch.cat([self._acquire(gp, part) for part in parts], -1)  # line 2
                    z = [_pick(parts, k, acq.argmax(-1), rows) for k in range(len(balls))]
                f, delta = f_of(z)                                          # line 3
                probes.append(z)                                            # line 4
                values.append(f)
                deltas.append(delta)
                if self.n_init <= i + 1 < self.iterations:                  # line 5
                    X = [torch.stack([p[k] for p in probes], 1) for k in range(len(balls))]
                    Y = torch.stack(values, 1)                              # (N, i + 1)
                    gp.condition(X, _standardise(Y))
        Y = torch.stack(values, 1)
        self.last_history = Y.detach()
        best_i = Y.argmax(-1)
        self.last_f = Y[rows, best_i]
        return torch.stack(deltas, 1)[rows, best_i]

    def _acquire(self, gp, part) -> torch.Tensor:
        """Alg. 1, line 2: the acquisition at the candidates ``part``, ``(N, c)``: the
        surrogate's own ``acquire`` where it has one (the botorch surrogate), else the UCB
        line :meth:`_ucb` on its posterior."""
        acquire = getattr(gp, "acquire", None)
        return acquire(part) if acquire is not None else self._ucb(gp, part)

    def _ucb(self, gp: _ExactGP, part) -> torch.Tensor:
        """Alg. 1, line 2: ``UCB = mu + sqrt(beta) sigma`` at the candidates ``part``,
        ``(N, c)``; a candidate already probed (posterior variance ~ the noise) would spend a
        query on a known value (vertices are drawn with replacement): it gets -1e9."""
        mu, var = gp.posterior(part)
        u = mu + math.sqrt(self.beta) * var.clamp_min(0).sqrt()
        return torch.where(var > 2 * gp.noise, u, torch.full_like(u, -1e9))

    def make_surrogate(self, n: int, lengthscale: float, device):
        """The GP of Algorithm 1 for ``n`` states, initial lengthscale ``lengthscale`` (in the
        unit-ball coordinates): :class:`_MaternGP`, :class:`_FittedGP` if ``fit_steps``, or
        :class:`~rgcrl_trl.attacks.surrogate.BotorchSurrogate` if ``surrogate="botorch"``.

        The one place a surrogate is chosen. Another one plugs in by overriding this method
        with an object offering ``condition(x, y)`` and either ``acquire(xc) -> (N, C)``
        (its own acquisition) or ``posterior(xc) -> (mean, var)`` and ``noise`` (read by the
        UCB line, :class:`_ExactGP`).
        """
        if self.surrogate == "botorch":
            return BotorchSurrogate(n, lengthscale, self.noise, self.acquisition, self.beta)
        if self.fit_steps:
            return _FittedGP(n, lengthscale, self.noise, self.fit_steps, device)
        return _MaternGP(lengthscale, 1.0, self.noise)

    # ------------------------------------------------------------------ candidates
    def _counts(self) -> tuple[int, int, int]:
        """Candidates per iteration: ``(vertices, uniform, local)``, summing to ``C``."""
        C = self.n_candidates
        n_local = int(round(self.local_frac * C))
        n_vertex = min(int(round(self.vertex_frac * C)), C - n_local)
        return n_vertex, C - n_local - n_vertex, n_local

    def _initial(self, n, ball_dims, dev) -> list[torch.Tensor]:
        """A first probe per state, from the shared candidates' distribution."""
        g = self.generator
        n_vertex, n_uniform, _ = self._counts()
        at_vertex = (torch.rand(n, 1, generator=g, device=g.device) * (n_vertex + n_uniform)
                     < n_vertex).to(dev)
        return [torch.where(at_vertex, sample_l1_vertices((n,), d, 1.0, generator=g, device=dev),
                            _unit_l1_ball((n,), d, g, dev)) for d in ball_dims]

    def _propose(self, X, incumbent, rows) -> list[list[torch.Tensor]]:
        """This iteration's candidate sets, each a list over balls: random vertices and
        uniform draws ``(c, d)`` shared by all states, draws around each state's incumbent
        ``(N, c, d)``."""
        g, dev = self.generator, rows.device
        n_vertex, n_uniform, n_local = self._counts()
        parts = []
        if n_vertex:
            parts.append([sample_l1_vertices((n_vertex,), x.shape[-1], 1.0, generator=g,
                                             device=dev) for x in X])
        if n_uniform:
            parts.append([_unit_l1_ball((n_uniform,), x.shape[-1], g, dev) for x in X])
        if n_local:                        # uniform in a small ball, projected back
            local = []
            for x in X:
                e, s = _unit_l1_ball_parts((rows.shape[0], n_local), x.shape[-1], g, dev)
                local.append(project_l1_ball(torch.addcmul(
                    x[rows, incumbent].unsqueeze(1), e, s.mul_(self.local_radius)), 1.0))
            parts.append(local)
        return parts

    def _median(self, ball_dims: tuple[int, ...], vertex_frac: float) -> float:
        key = (ball_dims, vertex_frac)
        if key not in self._median_cache:
            # the heuristic is a constant of the domain: a generator of its own
            g = torch.Generator().manual_seed(sum(ball_dims))
            self._median_cache[key] = _median_distance(ball_dims, vertex_frac, g)
        return self._median_cache[key]
