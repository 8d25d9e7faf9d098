"""torch.compile of one black-box BO iteration (docs/benchmarks.md, "Levers"): eager vs compiled
time for the 8 iterations of I = 10 at Push dimensions (N = C = 256, two 18-wide balls), on
random probes, and whether the picked candidates agree. The uniform draws are made outside
(they stay eager in any case). Measured, not adopted (docs/benchmarks.md).

    python benchmarks/bench_blackbox_compile.py
"""
import math
import time

import torch

from rgcrl_trl.attacks.blackbox import _matern52_posterior

torch.set_num_threads(1)


def parts_from_u(u, d):
    """rgcrl_trl.attacks.blackbox._unit_l1_ball_parts on given uniforms (out of place)."""
    v = u[..., :d].mul(2).sub(1)
    e = v.abs().clamp_max(1 - 2.0 ** -24).neg().log1p().neg()
    denom = e.sum(-1, keepdim=True).sub(torch.log1p(-u[..., d:]))
    return e.copysign(v), denom.reciprocal()


def project_fixed(x):
    """``perturbation.project_l1_ball`` (unit radius, float32) with a fixed number of passes
    (no data-dependent exit), so that the compiler sees one graph."""
    a = x.abs()
    s = a.sum(-1, keepdim=True)
    theta = (s - 1) / a.shape[-1]
    for _ in range(4):   # Michelot passes (converges in <= 3-4 here); fixed count for the compiler
        active = a > theta
        theta = (torch.where(active, a, 0).sum(-1, keepdim=True) - 1) / active.sum(-1, keepdim=True).clamp_min(1)
    return torch.where(s > 1, (a - theta).clamp_min(0).copysign(x), x)


def bo_iteration(X, Yn, inc, u_uni, u_loc, lengthscale: float, noise: float, beta: float, radius: float):
    n = Yn.shape[0]
    rows = torch.arange(n)
    uni = [parts_from_u(u, x.shape[-1]) for u, x in zip(u_uni, X)]
    loc = []
    for u, x in zip(u_loc, X):
        e, s = parts_from_u(u, x.shape[-1])
        loc.append(project_fixed(torch.addcmul(x[rows, inc].unsqueeze(1), e, s * radius)))
    mu1, v1 = _matern52_posterior(X, Yn, uni, lengthscale, 1.0, noise)
    mu2, v2 = _matern52_posterior(X, Yn, loc, lengthscale, 1.0, noise)
    ucb = torch.cat([mu1 + math.sqrt(beta) * v1.clamp_min(0).sqrt(), mu2 + math.sqrt(beta) * v2.clamp_min(0).sqrt()], -1)
    return ucb.argmax(-1)

if __name__ != "__main__":
    raise SystemExit("run as a script")

N, C, dims = 256, 256, [18, 18]
g = torch.Generator().manual_seed(0)
def inputs(i):
    X = [torch.rand(N, i, d, generator=g) * 2 / d - 1 / d for d in dims]
    Yn = torch.randn(N, i, generator=g)
    inc = Yn.argmax(-1)
    u_uni = [torch.rand(N, C // 2, d + 1, generator=g) for d in dims]
    u_loc = [torch.rand(N, C // 2, d + 1, generator=g) for d in dims]
    return X, Yn, inc, u_uni, u_loc
args = dict(lengthscale=0.5, noise=1e-3, beta=2.0, radius=0.25)
cstep = torch.compile(bo_iteration, dynamic=True)
t0 = time.time()
for i in range(2, 10):
    X, Yn, inc, uu, ul = inputs(i)
    cstep(X, Yn, inc, uu, ul, **args)
print("compile s", time.time() - t0)
te = tc = 0; mism = 0
for rep in range(3):
    for i in range(2, 10):
        X, Yn, inc, uu, ul = inputs(i)
        t = time.thread_time(); a = bo_iteration(X, Yn, inc, uu, ul, **args); te += time.thread_time() - t
        t = time.thread_time(); b = cstep(X, Yn, inc, uu, ul, **args); tc += time.thread_time() - t
        mism += int((a != b).sum())
print(f"eager {te/3*1e3:.1f} ms per 8 iterations, compiled {tc/3*1e3:.1f} ms, mismatched picks {mism} / {3*8*N}")
