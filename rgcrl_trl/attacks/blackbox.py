"""Black-box attack with Bayesian optimisation (paper, Sec. III-A-1, Algorithm 1).

For every state of a batch, maximise ``f(Delta, s, g, pi)`` (Eq. 4) over the budget of Eq. 5 by
querying the policy only (never its gradients): a Gaussian-process surrogate of ``f`` is fitted
to the memory ``M = {(Delta_i, f_i)}``, the next probe maximises the UCB acquisition, it is
evaluated, added to ``M``, and the GP is updated (Alg. 1, lines 1-6). The attack returns the
best probe in ``M``, which is feasible because every probe is drawn inside the budget.

Choices (the paper gives none of them; defaults in brackets):

* Batching: one independent GP per state, all batched over ``N`` (a batch-mode gpytorch
  ``ExactGP`` when hyper-parameters are fitted, else :func:`_matern52_posterior`, the same
  exact posterior in closed form); each iteration probes one new ``Delta`` per state, so one
  iteration costs one batched policy call for the whole batch. Chosen over a single GP on
  ``(s, Delta)`` because ``f`` of different states are different functions and the
  per-state GPs are exact, small (``<= I`` points) and embarrassingly parallel.
* Budget of queries [``iterations=10``]: ``I`` policy queries per state in total, of which
  the first ``n_init`` [2] are drawn from the candidates' distribution (with an empty memory
  the UCB of the prior is constant, so its argmax is arbitrary). ``1`` more batched call
  gives ``pi(s||g)``.
* Surrogate [Matern-5/2, zero mean, fixed hyperparameters]: inputs are the deviation from
  ``Delta_bar`` divided by the budget of its block (each ball becomes the unit L1 ball),
  outputs are standardised per state; lengthscale = ``lengthscale`` [1.0] x the median
  pairwise distance of draws from the candidate distribution, outputscale 1, noise variance
  1e-3. Marginal-likelihood fitting (``fit_steps`` Adam steps on the summed batch MLL) is
  off by default [0]: with ``<= I`` points per GP it is poorly determined and it dominates
  the cost. The UCB is evaluated from the exact posterior mean and *marginal* variance
  (tested equal to gpytorch's own q=1 posterior); gpytorch's ``model(x)`` builds the joint
  ``C x C`` test covariance.
* Acquisition [``beta=2.0``]: ``UCB(Delta) = mu(Delta) + sqrt(beta) sigma(Delta)`` (botorch's
  ``UpperConfidenceBound`` definition), maximised over a fresh candidate set per iteration
  [``n_candidates=16``]. By default every candidate is a random **vertex** of the budget
  (``vertex_frac`` [1.0]; the whole budget of each ball on one coordinate), one set shared
  by all states: the optimum of a locally linear ``f`` is a vertex, and uniform points of a
  high-dimensional L1 ball are far from all of them. ``vertex_frac < 1`` adds uniform draws
  inside the budget (shared), ``local_frac`` [0.0] per-state draws around the incumbent
  (uniform in an L1 ball of ``local_radius`` [0.25] of the budget, projected back).
  Candidates already probed are skipped. Strength and cost of these choices:
  ``docs/attacks.md`` (frontier).
* Search space: everything is drawn in the unit-ball coordinates the GP reads, so
  candidates are never rescaled; only the probe sent to the policy is mapped to the budget.

What it does not do: no gradient-based optimisation of the acquisition (candidate search
only), no batch (q > 1) acquisition, and no GP shared across states or calls. With ten
queries it is not stronger than random search over the vertices (``docs/attacks.md``).
"""
from __future__ import annotations

import math

import gpytorch
import torch

from .base import DeltaAttack
from .perturbation import sample_l1_vertices

__all__ = ["BlackBoxAttack"]


class _BatchGP(gpytorch.models.ExactGP):
    """``batch_shape`` independent exact GPs (zero mean, scaled Matern kernel)."""

    def __init__(self, train_x, train_y, likelihood, batch_shape, nu=2.5):
        super().__init__(train_x, train_y, likelihood)
        self.mean_module = gpytorch.means.ZeroMean(batch_shape=batch_shape)
        self.covar_module = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.MaternKernel(nu=nu, batch_shape=batch_shape),
            batch_shape=batch_shape)

    def forward(self, x):
        return gpytorch.distributions.MultivariateNormal(self.mean_module(x),
                                                         self.covar_module(x))


def _median_distance(d: int, generator: torch.Generator, n: int = 128,
                     ball_dims: tuple[int, ...] | None = None, vertex_frac: float = 0.0
                     ) -> float:
    """Median pairwise L2 distance of draws from the candidate distribution.

    ``ball_dims=None``: uniform draws in one unit L1 ball of dimension ``d`` (the domain of
    the gpytorch path). Otherwise the product of unit balls of sizes ``ball_dims``, a share
    ``vertex_frac`` of the draws at random vertices and the rest uniform inside (the
    candidates of :meth:`BlackBoxAttack._search`).
    """
    from .perturbation import sample_l1_ball
    if ball_dims is None:
        x = sample_l1_ball((n,), d, 1.0, generator=generator, dtype=torch.float64)
    else:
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


def _project_unit_l1(x: torch.Tensor) -> torch.Tensor:
    """Exact Euclidean projection of every row onto the unit L1 ball (last dim).

    Michelot's (1986) fixed point instead of the sort of
    :func:`~rgcrl_trl.attacks.perturbation.project_l1_ball`: ``theta`` is the mean excess
    over 1 of the entries above the current ``theta``; the active set only shrinks, so it
    stops after at most ``d`` passes (2-4 here) at the exact threshold. Same result up to
    float rounding (``tests/test_attacks.py``), about 1.7x faster on ``(32768, 19)``.
    """
    a = x.abs()
    s = a.sum(-1, keepdim=True)
    theta = (s - 1) / a.shape[-1]
    active = a > theta
    for _ in range(a.shape[-1]):
        theta = (torch.where(active, a, 0).sum(-1, keepdim=True) - 1) / \
            active.sum(-1, keepdim=True).clamp_min(1)
        now = a > theta
        if torch.equal(now, active):
            break
        active = now
    return torch.where(s > 1, (a - theta).clamp_min_(0).copysign_(x), x)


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


def _matern52_posterior(x: list[torch.Tensor], y: torch.Tensor, xc: list[torch.Tensor],
                        lengthscale: float, outputscale: float, noise: float):
    """GP posterior mean and marginal variance at candidates, batch ``(N,)``, Matern-5/2.

    ``x`` (probes, ``(N, n, d_k)``) and ``xc`` (candidates, ``(N, C, d_k)``, ``(C, d_k)``
    when every state shares them, or a pair ``(e, s)`` with ``s`` of shape ``(N, C, 1)`` for
    the candidates ``e * s``) come as blocks
    of coordinates ``k`` whose concatenation is the GP input; ``y`` is ``(N, n)``. Squared
    distances are summed block by block from ``|c|^2 + |x|^2 - 2 c.x`` (one batched product
    per block), so the ``(N, C, D)`` candidate tensor is never concatenated nor rescaled.
    Same numbers as gpytorch's exact posterior with a ``ScaleKernel(MaternKernel(nu=2.5))``
    of fixed hyper-parameters (``tests/test_attacks.py``).
    """
    inv_l2 = 1.0 / lengthscale ** 2
    xx = sum(torch.cdist(b, b).pow(2) for b in x) * inv_l2                     # (N, n, n)
    cx = 0
    for b, bc in zip(x, xc):       # a block is a tensor c, or (e, s) standing for c = e * s
        e, s = bc if isinstance(bc, tuple) else (bc, None)
        if e.dim() == 2:           # (C, d_k): one candidate set shared by every state
            ex = (b @ e.T).transpose(-1, -2)                                  # (N, C, n)
        else:
            ex = e @ b.transpose(-1, -2)                                      # (N, C, n)
        e2 = torch.linalg.vector_norm(e, dim=-1, keepdim=True).square_()      # ([N,] C, 1)
        if s is not None:
            ex, e2 = ex * s, e2 * s.square()
        cx = cx + (e2 + b.square().sum(-1).unsqueeze(-2)).sub_(ex, alpha=2.0)
    cx = (cx * inv_l2).clamp_min_(0)                                          # (N, C, n)

    def matern(d2):
        r = d2.sqrt().mul_(math.sqrt(5.0))
        return (1.0 + r + r * r / 3.0) * torch.exp(-r) * outputscale

    k_xx = matern(xx) + noise * torch.eye(xx.shape[-1], dtype=xx.dtype, device=xx.device)
    chol = torch.linalg.cholesky(k_xx)                                        # (N, n, n)
    k_cx = matern(cx)                                                         # (N, C, n)
    w = torch.cholesky_solve(y.unsqueeze(-1), chol)                           # (N, n, 1)
    mean = (k_cx @ w).squeeze(-1)
    v = torch.linalg.solve_triangular(chol, k_cx.transpose(-1, -2), upper=False)  # (N, n, C)
    var = outputscale - (v * v).sum(-2)
    return mean, var


class BlackBoxAttack(DeltaAttack):
    """Algorithm 1, batched over states (see the module docstring for every choice).

    Args:
        policy, delta_m, delta_a: see :class:`~rgcrl_trl.attacks.base.DeltaAttack`.
        iterations: ``I``, policy queries per state (default 10), ``>= n_init``.
        n_init: initial uniform probes (default 2).
        beta: UCB weight (default 2.0).
        n_candidates: candidates per state and iteration (default 16).
        vertex_frac: share of the candidates that are random vertices of the set, shared
            by every state (default 1.0).
        local_frac, local_radius: share and radius (fraction of the budget) of the
            candidates drawn around each state's incumbent (defaults 0.0, 0.25); the rest
            are uniform in the budget, shared by every state.
        lengthscale: kernel lengthscale in units of the median pairwise distance (1.0).
        noise: GP noise variance on the standardised outputs (1e-3).
        fit_steps: Adam steps of marginal-likelihood fitting per iteration (0: none).

    After a call ``last_f`` holds the best ``f`` found per state, and ``last_history`` the
    ``(N, I)`` matrix of all probed values.
    """

    def __init__(self, policy, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 iterations: int = 10, n_init: int = 2, beta: float = 2.0,
                 n_candidates: int = 16, vertex_frac: float = 1.0, local_frac: float = 0.0,
                 local_radius: float = 0.25,
                 lengthscale: float = 1.0, noise: float = 1e-3, fit_steps: int = 0, **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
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
        self._median_cache: dict[tuple, float] = {}
        self.last_f: torch.Tensor | None = None
        self.last_history: torch.Tensor | None = None

    # ------------------------------------------------------------------ helpers
    def _candidates(self, best, n, dims, dev):
        """(N, C, size) candidates inside the budget: around ``best`` and uniform."""
        P, C = self.perturbation, self.n_candidates
        n_local = int(round(self.local_frac * C))
        parts = []
        if C - n_local:
            parts.append(P.sample((C - n_local, n), dims, generator=self.generator, device=dev))
        if n_local:
            step = P.sample((n_local, n), dims, generator=self.generator, device=dev)
            parts.append(P.project(best.unsqueeze(0) + self.local_radius * step, dims))
        return torch.cat(parts, 0).transpose(0, 1)

    def _gp(self, n, dim, dev):
        batch = torch.Size([n])
        likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch).to(dev)
        model = _BatchGP(None, None, likelihood, batch).to(dev)
        model.covar_module.base_kernel.lengthscale = self.lengthscale * self._median(dim)
        model.covar_module.outputscale = 1.0
        likelihood.noise = self.noise
        return model, likelihood

    @staticmethod
    def _posterior(model, likelihood, x, y, xc):
        """Exact GP posterior mean and marginal variance at ``xc`` (N, C, D), batch (N,).

        The same numbers as ``model.eval(); model(xc[..., None, :])`` (a q=1 posterior per
        candidate, as botorch evaluates UCB), computed with the model's own kernel but without
        the joint test covariance gpytorch would build (~10x faster at N=C=256).
        """
        kern = model.covar_module
        k_xx = kern(x).to_dense()
        k_xx = k_xx + likelihood.noise.unsqueeze(-1) * torch.eye(x.shape[-2], dtype=x.dtype,
                                                                 device=x.device)
        chol = torch.linalg.cholesky(k_xx)                          # (N, n, n)
        k_cx = kern(xc, x).to_dense()                               # (N, C, n)
        v = torch.linalg.solve_triangular(chol, k_cx.transpose(-1, -2), upper=False)  # (N,n,C)
        w = torch.cholesky_solve(y.unsqueeze(-1), chol)             # (N, n, 1)
        mean = (k_cx @ w).squeeze(-1)
        var = kern(xc, diag=True) - (v * v).sum(-2)
        return mean, var

    def _fit(self, model, likelihood, x, y):
        model.train()
        likelihood.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(likelihood, model)
        opt = torch.optim.Adam(model.parameters(), lr=0.1)
        for _ in range(self.fit_steps):
            opt.zero_grad()
            loss = -mll(model(x), y).sum()
            loss.backward()
            opt.step()

    # ------------------------------------------------------------------ Algorithm 1
    def _search(self, flat, obs, clean_action, dims):
        if self.fit_steps:
            return self._search_gpytorch(flat, obs, clean_action, dims)
        P, n, dev, g = self.perturbation, flat.shape[0], flat.device, self.generator
        balls = [b for b in P.blocks(dims) if b.radius > 0]   # inactive blocks stay at 0
        dim = sum(b.stop - b.start for b in balls)
        rows = torch.arange(n, device=dev)

        def query(z):  # z: per active ball, (N, d_b) in the unit ball
            delta = P.zeros(n, dims, device=dev)
            for b, zb in zip(balls, z):
                delta[:, b.start:b.stop] = zb * b.radius
            with torch.no_grad():
                return self._f(flat, obs, delta, dims, clean_action), delta

        C = self.n_candidates
        n_local = int(round(self.local_frac * C))
        n_vertex = min(int(round(self.vertex_frac * C)), C - n_local)
        n_uniform = C - n_local - n_vertex
        ball_dims = tuple(b.stop - b.start for b in balls)

        def initial():  # a first probe per state, from the shared candidates' distribution
            at_vertex = (torch.rand(n, 1, generator=g, device=g.device) * (n_vertex + n_uniform)
                         < n_vertex).to(dev)
            return [torch.where(at_vertex,
                                sample_l1_vertices((n,), d, 1.0, generator=g, device=dev),
                                _unit_l1_ball((n,), d, g, dev)) for d in ball_dims]

        probes = [initial() for _ in range(self.n_init)]
        queried = [query(z) for z in probes]
        values, deltas = [q[0] for q in queried], [q[1] for q in queried]
        share = n_vertex / max(n_vertex + n_uniform, 1)
        lengthscale = self.lengthscale * self._median(dim, ball_dims, share)
        for _ in range(self.n_init, self.iterations):
            Y = torch.stack(values, 1)                                  # (N, i)
            mean, std = Y.mean(-1, keepdim=True), Y.std(-1, keepdim=True)
            Yn = (Y - mean) / std.clamp_min(1e-9)
            Yn = torch.where(std > 1e-9, Yn, torch.zeros_like(Yn))
            X = [torch.stack([z[k] for z in probes], 1) for k in range(len(balls))]  # (N, i, d)
            incumbent = Y.argmax(-1)
            parts = []                         # candidate sets, each a list over balls
            if n_vertex:                       # random vertices, (c, d) shared by all states
                parts.append([sample_l1_vertices((n_vertex,), x.shape[-1], 1.0, generator=g,
                                                 device=dev) for x in X])
            if n_uniform:                      # uniform in the budget, shared by all states
                parts.append([_unit_l1_ball((n_uniform,), x.shape[-1], g, dev) for x in X])
            if n_local:                        # around each state's incumbent, projected
                local = []
                for x in X:
                    e, s = _unit_l1_ball_parts((n, n_local), x.shape[-1], g, dev)
                    local.append(_project_unit_l1(torch.addcmul(
                        x[rows, incumbent].unsqueeze(1), e, s.mul_(self.local_radius))))
                parts.append(local)
            with torch.no_grad():
                ucb = []
                for part in parts:
                    mu, var = _matern52_posterior(X, Yn, part, lengthscale, 1.0, self.noise)
                    u = mu + math.sqrt(self.beta) * var.clamp_min(0).sqrt()
                    # a candidate already probed (posterior variance ~ the noise) would spend
                    # a query on a known value: vertices are drawn with replacement
                    ucb.append(torch.where(var > 2 * self.noise, u, torch.full_like(u, -1e9)))
                pick = torch.cat(ucb, -1).argmax(-1)                    # Alg. 1 line 2
            z = [_pick(parts, k, pick, rows) for k in range(len(balls))]
            probes.append(z)                                            # lines 3-4
            f, delta = query(z)
            values.append(f)
            deltas.append(delta)
        Y = torch.stack(values, 1)
        self.last_history = Y.detach()
        best_i = Y.argmax(-1)
        self.last_f = Y[rows, best_i]
        return torch.stack(deltas, 1)[rows, best_i]

    def _median(self, dim: int, ball_dims: tuple[int, ...] | None = None,
                vertex_frac: float = 0.0) -> float:
        key = (dim, ball_dims, vertex_frac)
        if key not in self._median_cache:
            g = torch.Generator().manual_seed(dim)  # the heuristic is a constant of the domain
            self._median_cache[key] = _median_distance(dim, g, ball_dims=ball_dims,
                                                       vertex_frac=vertex_frac)
        return self._median_cache[key]

    def _search_gpytorch(self, flat, obs, clean_action, dims):
        """The same search with gpytorch models whose hyper-parameters are fitted
        (``fit_steps > 0``); candidates drawn in the budget's own units."""
        P, n, dev = self.perturbation, flat.shape[0], flat.device
        rvec = P.radius_vector(dims, dev)
        active = (rvec > 0).nonzero().squeeze(-1)
        scale = rvec[active]

        def z(delta):  # GP input: each ball mapped to the unit L1 ball; inactive coords dropped
            return delta.index_select(-1, active) / scale

        def query(delta):
            with torch.no_grad():
                return self._f(flat, obs, delta, dims, clean_action)

        probes = [P.sample(n, dims, generator=self.generator, device=dev)
                  for _ in range(self.n_init)]
        values = [query(d) for d in probes]
        model, likelihood = self._gp(n, int(active.numel()), dev)
        for _ in range(self.n_init, self.iterations):
            X = torch.stack(probes, 1)                         # (N, i, size)
            Y = torch.stack(values, 1)                         # (N, i)
            mean, std = Y.mean(-1, keepdim=True), Y.std(-1, keepdim=True)
            Yn = (Y - mean) / std.clamp_min(1e-9)
            Yn = torch.where(std > 1e-9, Yn, torch.zeros_like(Yn))
            Xz = z(X)
            best = X[torch.arange(n, device=dev), Y.argmax(-1)]  # incumbent (N, size)
            if self.fit_steps:
                model.set_train_data(Xz, Yn, strict=False)
                with torch.enable_grad():
                    self._fit(model, likelihood, Xz, Yn)
                model.eval()
            cand = self._candidates(best, n, dims, dev)         # (N, C, size)
            with torch.no_grad():
                mu, var = self._posterior(model, likelihood, Xz, Yn, z(cand))
                ucb = mu + math.sqrt(self.beta) * var.clamp_min(0).sqrt()
            pick = cand[torch.arange(n, device=dev), ucb.argmax(-1)]  # Alg. 1 line 2
            probes.append(pick)                                 # lines 3-4
            values.append(query(pick))
        X = torch.stack(probes, 1)
        Y = torch.stack(values, 1)
        self.last_history = Y.detach()
        best_i = Y.argmax(-1)
        self.last_f = Y[torch.arange(n, device=dev), best_i]
        return X[torch.arange(n, device=dev), best_i]
