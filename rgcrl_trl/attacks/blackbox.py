"""Black-box attack with Bayesian optimisation (paper, Sec. III-A-1, Algorithm 1).

For every state of a batch, maximise ``f(Delta, s, g, pi)`` (Eq. 4) over the budget of Eq. 5 by
querying the policy only (never its gradients): a Gaussian-process surrogate of ``f`` is fitted
to the memory ``M = {(Delta_i, f_i)}``, the next probe maximises the UCB acquisition, it is
evaluated, added to ``M``, and the GP is updated (Alg. 1, lines 1-6). The attack returns the
best probe in ``M``, which is feasible because every probe is drawn inside the budget.

Choices (the paper gives none of them; defaults in brackets):

* Batching: one independent GP per state, all in a single batch-mode gpytorch ``ExactGP``
  with ``batch_shape = [N]``; each iteration probes one new ``Delta`` per state, so one
  iteration costs one batched policy call for the whole batch. Chosen over a single GP on
  ``(s, Delta)`` because ``f`` of different states are different functions and the
  per-state GPs are exact, small (``<= I`` points) and embarrassingly parallel.
* Budget of queries [``iterations=10``]: ``I`` policy queries per state in total, of which
  the first ``n_init`` [2] are uniform in the budget (with an empty memory the UCB of the
  prior is constant, so its argmax is arbitrary). ``1`` more batched call gives
  ``pi(s||g)``.
* Surrogate [Matern-5/2, zero mean, fixed hyperparameters]: inputs are the deviation from
  ``Delta_bar`` divided by the budget of its block (each ball becomes the unit L1 ball),
  outputs are standardised per state; lengthscale = ``lengthscale`` x the median pairwise
  distance of uniform draws in that domain [1.0], outputscale 1, noise variance 1e-3.
  Marginal-likelihood fitting (``fit_steps`` Adam steps on the summed batch MLL) is off by
  default [0]: with ``<= I`` points per GP it is poorly determined and it dominates the cost.
  The UCB is evaluated from the exact posterior mean and *marginal* variance computed with
  the model's kernel (:meth:`BlackBoxAttack._posterior`, tested equal to gpytorch's own
  q=1 posterior): gpytorch's ``model(x)`` builds the joint ``C x C`` test covariance, which
  made one iteration ~10x slower at ``N = C = 256``.
* Cost (measured, 1 thread, Reach, ``N = 256``, ``I = 10``, ``C = 256``): ~0.35 s per batch,
  ~700 policy forward passes' worth; ``C = 128`` halves it for a ~5% weaker attack.
* Acquisition [``beta=2.0``]: ``UCB(Delta) = mu(Delta) + sqrt(beta) sigma(Delta)`` (botorch's
  ``UpperConfidenceBound`` definition), maximised over a fresh random candidate set per state
  and iteration [``n_candidates=256``]: a fraction ``local_frac`` [0.5] is drawn around the
  current best probe (uniform in an L1 ball of ``local_radius`` [0.25] of the budget, then
  projected onto the budget), the rest uniformly in the budget.

What it does not do: no gradient-based optimisation of the acquisition (candidate search
only), no batch (q > 1) acquisition, and no GP shared across states or calls.
"""
from __future__ import annotations

import math

import gpytorch
import torch

from .base import DeltaAttack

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


def _median_distance(d: int, generator: torch.Generator, n: int = 128) -> float:
    """Median pairwise L2 distance of uniform draws in the unit-L1-ball product domain."""
    from .perturbation import sample_l1_ball
    x = sample_l1_ball((n,), d, 1.0, generator=generator, dtype=torch.float64)
    dist = torch.cdist(x, x)
    return float(dist[torch.triu_indices(n, n, 1).unbind()].median())


class BlackBoxAttack(DeltaAttack):
    """Algorithm 1, batched over states (see the module docstring for every choice).

    Args:
        policy, delta_m, delta_a: see :class:`~rgcrl_trl.attacks.base.DeltaAttack`.
        iterations: ``I``, policy queries per state (default 10), ``>= n_init``.
        n_init: initial uniform probes (default 2).
        beta: UCB weight (default 2.0).
        n_candidates: candidates per state and iteration (default 256).
        local_frac, local_radius: share and radius (fraction of the budget) of the
            candidates drawn around the incumbent (defaults 0.5, 0.25).
        lengthscale: kernel lengthscale in units of the median pairwise distance (1.0).
        noise: GP noise variance on the standardised outputs (1e-3).
        fit_steps: Adam steps of marginal-likelihood fitting per iteration (0: none).

    After a call ``last_f`` holds the best ``f`` found per state, and ``last_history`` the
    ``(N, I)`` matrix of all probed values.
    """

    def __init__(self, policy, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 iterations: int = 10, n_init: int = 2, beta: float = 2.0,
                 n_candidates: int = 256, local_frac: float = 0.5, local_radius: float = 0.25,
                 lengthscale: float = 1.0, noise: float = 1e-3, fit_steps: int = 0, **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
        if not (isinstance(n_init, int) and n_init >= 1):
            raise ValueError(f"n_init must be an int >= 1, got {n_init!r}")
        if not (isinstance(iterations, int) and iterations >= n_init):
            raise ValueError(f"iterations must be an int >= n_init={n_init}, got {iterations!r}")
        if not (isinstance(n_candidates, int) and n_candidates >= 1):
            raise ValueError(f"n_candidates must be an int >= 1, got {n_candidates!r}")
        if not 0 <= local_frac <= 1:
            raise ValueError(f"local_frac must be in [0, 1], got {local_frac!r}")
        for name, v in (("beta", beta), ("local_radius", local_radius),
                        ("lengthscale", lengthscale), ("noise", noise)):
            if not (math.isfinite(float(v)) and float(v) >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if lengthscale <= 0 or noise < 1e-4:
            raise ValueError(f"lengthscale must be > 0 and noise >= 1e-4, got "
                             f"{lengthscale!r}, {noise!r}")
        self.iterations, self.n_init, self.beta = iterations, n_init, float(beta)
        self.n_candidates, self.local_frac = n_candidates, float(local_frac)
        self.local_radius, self.lengthscale = float(local_radius), float(lengthscale)
        self.noise, self.fit_steps = float(noise), int(fit_steps)
        self._median_cache: dict[int, float] = {}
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
        if dim not in self._median_cache:
            g = torch.Generator().manual_seed(dim)  # the heuristic is a constant of the domain
            self._median_cache[dim] = _median_distance(dim, g)
        model.covar_module.base_kernel.lengthscale = self.lengthscale * self._median_cache[dim]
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
