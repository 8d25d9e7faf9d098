"""GP surrogates of the black-box attack (Algorithm 1, line 5): a batch of N independent
exact GPs, one per attacked state, and the posterior mean and variance its UCB reads.

:class:`_MaternGP` (closed form, fixed hyper-parameters) is the default; :class:`_FittedGP`
is a gpytorch model whose hyper-parameters take a few marginal-likelihood steps
(``BlackBoxAttack(fit_steps > 0)``). Both share :class:`_ExactGP`'s posterior equations.
:class:`BotorchSurrogate` (``BlackBoxAttack(surrogate="botorch")``) is a botorch
``SingleTaskGP`` of the same kernel and hyper-parameters with a botorch acquisition function
on it (``UpperConfidenceBound`` by default, or any analytic or Monte-Carlo one).
"""
from __future__ import annotations

import math
import warnings
from typing import Callable

import gpytorch
import torch

__all__ = ["BotorchSurrogate"]   # the rest: building blocks of rgcrl_trl.attacks.blackbox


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



class _ExactGP:
    """Exact GP regression, a batch of ``N`` independent GPs: the posterior the UCB reads.

    :meth:`condition` (Alg. 1, line 5) factorises ``K = k(X, X) + noise I = L L^T`` and
    solves ``alpha = K^-1 y``; :meth:`posterior` returns, per state and candidate, the mean
    ``k(c, X) alpha`` and the marginal variance ``k(c, c) - |L^-1 k(X, c)|^2`` (a q=1
    posterior per candidate, as botorch's ``UpperConfidenceBound`` evaluates it; the joint
    test covariance is never built). A subclass gives the kernel (``_k_train``,
    ``_k_cross``, ``_k_prior``) and ``noise``, a float or an ``(N, 1)`` tensor.

    Inputs ``x`` are lists of coordinate blocks, ``(N, n, d_k)``; candidates ``xc`` are
    lists of blocks ``(N, C, d_k)`` or ``(C, d_k)`` (shared by every state); outputs ``y``
    are ``(N, n)``.
    """

    noise: float | torch.Tensor

    def condition(self, x, y: torch.Tensor) -> None:
        k_xx = self._k_train(x)                                                   # (N, n, n)
        noise = self.noise if isinstance(self.noise, float) else self.noise.unsqueeze(-1)
        eye = torch.eye(k_xx.shape[-1], dtype=k_xx.dtype, device=k_xx.device)
        self._chol = torch.linalg.cholesky(k_xx + noise * eye)                   # L
        self._alpha = torch.cholesky_solve(y.unsqueeze(-1), self._chol)          # (N, n, 1)
        self._x = x

    def posterior(self, xc) -> tuple[torch.Tensor, torch.Tensor]:
        k_cx = self._k_cross(xc, self._x)                                         # (N, C, n)
        mean = (k_cx @ self._alpha).squeeze(-1)
        v = torch.linalg.solve_triangular(self._chol, k_cx.transpose(-1, -2), upper=False)
        return mean, self._k_prior(xc) - (v * v).sum(-2)

    def _k_train(self, x) -> torch.Tensor:
        raise NotImplementedError

    def _k_cross(self, xc, x) -> torch.Tensor:
        raise NotImplementedError

    def _k_prior(self, xc):
        raise NotImplementedError


class _MaternGP(_ExactGP):
    """Matern-5/2 kernel of fixed hyper-parameters, in closed form (the default surrogate).

    Squared distances are summed block by block, the candidate-probe ones from
    ``|c|^2 + |x|^2 - 2 c.x`` (one batched product per block), so the ``(N, C, D)``
    candidate tensor is never concatenated nor rescaled. A candidate block may also be a
    pair ``(e, s)`` with ``s`` of shape ``(N, C, 1)``, standing for the candidates ``e * s``.
    Same numbers as gpytorch's exact posterior with a ``ScaleKernel(MaternKernel(nu=2.5))``
    of the same hyper-parameters (``tests/test_attacks.py``).
    """

    def __init__(self, lengthscale: float, outputscale: float, noise: float):
        self.inv_l2 = 1.0 / lengthscale ** 2
        self.outputscale, self.noise = outputscale, float(noise)

    def _matern(self, d2):
        r = d2.sqrt().mul_(math.sqrt(5.0))
        return (1.0 + r + r * r / 3.0) * torch.exp(-r) * self.outputscale

    def _k_train(self, x):
        return self._matern(sum(torch.cdist(b, b).pow(2) for b in x) * self.inv_l2)

    def _k_cross(self, xc, x):
        cx = 0
        for b, bc in zip(x, xc):   # a block is a tensor c, or (e, s) standing for c = e * s
            e, s = bc if isinstance(bc, tuple) else (bc, None)
            if e.dim() == 2:       # (C, d_k): one candidate set shared by every state
                ex = (b @ e.T).transpose(-1, -2)                                  # (N, C, n)
            else:
                ex = e @ b.transpose(-1, -2)                                      # (N, C, n)
            e2 = torch.linalg.vector_norm(e, dim=-1, keepdim=True).square_()      # ([N,] C, 1)
            if s is not None:
                ex, e2 = ex * s, e2 * s.square()
            cx = cx + (e2 + b.square().sum(-1).unsqueeze(-2)).sub_(ex, alpha=2.0)
        return self._matern((cx * self.inv_l2).clamp_min_(0))                   # (N, C, n)

    def _k_prior(self, xc):
        return self.outputscale


class _FittedGP(_ExactGP):
    """A batch-mode gpytorch :class:`_BatchGP` whose hyper-parameters (lengthscale,
    outputscale, noise) start at the fixed ones and take ``steps`` Adam steps (lr 0.1) on the
    summed exact marginal log-likelihood at every :meth:`condition` (``fit_steps > 0``)."""

    def __init__(self, n: int, lengthscale: float, noise: float, steps: int, device=None):
        batch = torch.Size([n])
        self.likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch).to(device)
        self.model = _BatchGP(None, None, self.likelihood, batch).to(device)
        self.model.covar_module.base_kernel.lengthscale = lengthscale
        self.model.covar_module.outputscale = 1.0
        self.likelihood.noise = noise
        self.steps = steps

    @property
    def noise(self) -> torch.Tensor:
        return self.likelihood.noise.detach()                                     # (N, 1)

    def condition(self, x, y):
        x = torch.cat(x, -1)                                                      # (N, n, D)
        self.model.set_train_data(x, y, strict=False)
        self.model.train()
        self.likelihood.train()
        mll = gpytorch.mlls.ExactMarginalLogLikelihood(self.likelihood, self.model)
        opt = torch.optim.Adam(self.model.parameters(), lr=0.1)
        with torch.enable_grad():
            for _ in range(self.steps):
                opt.zero_grad()
                loss = -mll(self.model(x), y).sum()
                loss.backward()
                opt.step()
        self.model.eval()
        self.likelihood.eval()
        with torch.no_grad():
            super().condition(x, y)

    def posterior(self, xc):
        n = self._x.shape[0]
        xc = torch.cat([b.expand(n, *b.shape) if b.dim() == 2 else b for b in xc], -1)
        with torch.no_grad():
            return super().posterior(xc)

    def _k_train(self, x):
        return self.model.covar_module(x).to_dense()

    def _k_cross(self, xc, x):
        return self.model.covar_module(xc, x).to_dense()

    def _k_prior(self, xc):
        return self.model.covar_module(xc, diag=True)


class BotorchSurrogate:
    """Algorithm 1's surrogate and acquisition as botorch objects, for ``n`` states.

    At every :meth:`condition` (Alg. 1, line 5) it builds :meth:`make_model`, a
    ``SingleTaskGP`` batched over the states with the default surrogate's kernel and fixed
    hyper-parameters (zero mean, ``ScaleKernel(MaternKernel(nu=2.5))``, outputscale 1, the
    given lengthscale and noise variance, no outcome transform, no fitting), and on it
    ``acquisition(model, y)``, a botorch ``AcquisitionFunction``; ``y`` is the ``(N, n)``
    matrix of standardised values the model was conditioned on (an expected improvement's
    ``best_f``: ``y.max(-1).values`` for a Monte-Carlo one, ``y.max(-1, keepdim=True).values``
    for an analytic one). Default: ``UpperConfidenceBound(model, beta)``, which is
    ``mu + sqrt(beta) sigma`` as the default surrogate's UCB line, so ``beta`` is the same
    number in both (``BlackBoxAttack.beta``, the config's ``ucb_beta``).

    :meth:`acquire` (Alg. 1, line 2) evaluates the acquisition at one q = 1 point per state
    and candidate; a candidate equal to one of the state's probes gets -1e9 (it would spend a
    query on a known value). :meth:`posterior` gives the model's marginal posterior, as the
    other surrogates do.

    What it does not do: it does not fit hyper-parameters, and it evaluates the acquisition
    on the attack's candidate sets only (no ``optimize_acqf``).
    """

    def __init__(self, n: int, lengthscale: float, noise: float,
                 acquisition: Callable | None = None, beta: float = 2.0):
        self.batch, self.lengthscale, self.noise = torch.Size([n]), float(lengthscale), float(noise)
        self.beta = float(beta)
        self.acquisition = acquisition if acquisition is not None else self._ucb

    def _ucb(self, model, y):
        from botorch.acquisition import UpperConfidenceBound
        return UpperConfidenceBound(model, beta=self.beta)

    def make_model(self, x: torch.Tensor, y: torch.Tensor):
        """The ``SingleTaskGP`` on inputs ``x`` ``(N, n, D)`` and outputs ``y`` ``(N, n)``."""
        from botorch import settings
        from botorch.models import SingleTaskGP

        batch = self.batch
        covar = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.MaternKernel(nu=2.5, batch_shape=batch), batch_shape=batch)
        likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch)
        with settings.validate_input_scaling(False), warnings.catch_warnings():
            warnings.simplefilter("ignore")        # float32 inputs on [-1, 1]: intended
            model = SingleTaskGP(x, y.unsqueeze(-1), likelihood=likelihood,
                                 covar_module=covar,
                                 mean_module=gpytorch.means.ZeroMean(batch_shape=batch),
                                 outcome_transform=None)
        covar.base_kernel.lengthscale = self.lengthscale
        covar.outputscale = 1.0
        likelihood.noise = self.noise
        return model.to(x).eval()

    def condition(self, x, y: torch.Tensor) -> None:
        self._x = torch.cat(x, -1)                                                # (N, n, D)
        self.model = self.make_model(self._x, y)
        self.acqf = self.acquisition(self.model, y)

    def _q1(self, xc) -> torch.Tensor:
        """Candidate blocks ``(C, d_k)`` or ``(N, C, d_k)`` -> ``(C, N, 1, D)``: one q = 1
        point per candidate (the t-batch) and state (the model's batch)."""
        n = self.batch[0]
        xc = torch.cat([b.expand(n, *b.shape) if b.dim() == 2 else b for b in xc], -1)
        return xc.transpose(0, 1).unsqueeze(-2)

    def acquire(self, xc) -> torch.Tensor:
        x = self._q1(xc)                                                          # (C, N, 1, D)
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            value = self.acqf(x).T                                                # (N, C)
        probed = (x.squeeze(-2).unsqueeze(-2) == self._x).all(-1).any(-1).T     # (N, C)
        return value.masked_fill(probed, -1e9)

    def posterior(self, xc) -> tuple[torch.Tensor, torch.Tensor]:
        with torch.no_grad():
            post = self.model.posterior(self._q1(xc))
        return post.mean[..., 0, 0].T, post.variance[..., 0, 0].T                # (N, C)


def _matern52_posterior(x: list[torch.Tensor], y: torch.Tensor, xc: list, lengthscale: float,
                        outputscale: float, noise: float):
    """GP posterior mean and marginal variance at ``xc``, ``(N, C)`` each, of the default
    surrogate (:class:`_MaternGP`) conditioned on ``(x, y)``."""
    gp = _MaternGP(lengthscale, outputscale, noise)
    gp.condition(x, y)
    return gp.posterior(xc)


def _standardise(y: torch.Tensor) -> torch.Tensor:
    """Per-state standardised outputs, ``(N, n)``; a constant row becomes zeros."""
    mean, std = y.mean(-1, keepdim=True), y.std(-1, keepdim=True)
    yn = (y - mean) / std.clamp_min(1e-9)
    return torch.where(std > 1e-9, yn, torch.zeros_like(yn))
