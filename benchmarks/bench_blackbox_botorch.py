"""botorch objects inside Algorithm 1: time of the default black-box attack against the same
attack with its surrogate replaced by botorch's ``SingleTaskGP`` (docs/attacks.md, botorch).

    python benchmarks/bench_blackbox_botorch.py     # ~10 s; needs botorch: pip install -e .[bench]

A batch of 256 PickAndPlace states (a random-init ``make_actor_critic`` policy, its normaliser
fitted on its own rollout), the default :class:`BlackBoxAttack` (I = 10, C = 16 vertices).
The botorch variant plugs in through :meth:`BlackBoxAttack.make_surrogate`: per update a
``SingleTaskGP`` batched over the states (zero mean, ``ScaleKernel(MaternKernel(2.5))``,
the attack's fixed hyper-parameters, no outcome transform, no fitting), and at the
candidates its ``posterior``: q = 1 per candidate (what ``UpperConfidenceBound`` reads), or
one joint q = C posterior per state whose diagonal is the same marginal variance (the
fastest botorch path found); the UCB line and the loop are the attack's own. Printed:
median ms per attack call of interleaved repeats (thread CPU time and wall time, one torch
thread) and their ratio to ours; whether the variants make the same picks; and, on one
update, the cost of ``UpperConfidenceBound(model)(X)`` against ``model.posterior(X)`` and
its values against the attack's UCB line.

What it does not do: it does not time hyper-parameter fitting (neither variant fits).
"""
from __future__ import annotations

import argparse
import math
import statistics
import time
import warnings

import gpytorch
import torch
from botorch import settings as botorch_settings
from botorch.acquisition import UpperConfidenceBound
from botorch.models import SingleTaskGP

from rgcrl_trl.attacks import BlackBoxAttack
from rgcrl_trl.attacks.measure import collect_states
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic


class BotorchGP:
    """The surrogate protocol of ``BlackBoxAttack`` (``condition``, ``posterior``,
    ``noise``) on a batch-mode botorch ``SingleTaskGP`` of fixed hyper-parameters."""

    def __init__(self, n: int, lengthscale: float, noise: float, joint: bool = False):
        self.batch, self.lengthscale, self.noise = torch.Size([n]), lengthscale, noise
        self.joint = joint

    def condition(self, x, y):
        batch = self.batch
        covar = gpytorch.kernels.ScaleKernel(
            gpytorch.kernels.MaternKernel(nu=2.5, batch_shape=batch), batch_shape=batch)
        likelihood = gpytorch.likelihoods.GaussianLikelihood(batch_shape=batch)
        self.model = SingleTaskGP(torch.cat(x, -1), y.unsqueeze(-1), likelihood=likelihood,
                                  covar_module=covar,
                                  mean_module=gpytorch.means.ZeroMean(batch_shape=batch),
                                  outcome_transform=None)
        covar.base_kernel.lengthscale = self.lengthscale
        covar.outputscale = 1.0
        likelihood.noise = self.noise
        self.model.eval()

    def q1(self, xc) -> torch.Tensor:
        """Candidate blocks -> ``(C, N, 1, D)``: one q=1 point per candidate and state."""
        n = self.batch[0]
        xc = torch.cat([b.expand(n, *b.shape) if b.dim() == 2 else b for b in xc], -1)
        return xc.transpose(0, 1).unsqueeze(-2)

    def posterior(self, xc):
        if self.joint:                  # (N, C, D): the C x C covariance, its diagonal
            post = self.model.posterior(self.q1(xc).squeeze(-2).transpose(0, 1))
            return post.mean[..., 0], post.variance[..., 0]
        post = self.model.posterior(self.q1(xc))
        return post.mean[..., 0, 0].T, post.variance[..., 0, 0].T          # (N, C) each


class BotorchBlackBox(BlackBoxAttack):
    def __init__(self, *args, joint: bool = False, **kwargs):
        super().__init__(*args, **kwargs)
        self.joint = joint

    def make_surrogate(self, n, lengthscale, device):
        self.gp = BotorchGP(n, lengthscale, self.noise, self.joint)
        return self.gp


def timed(fn):
    w, c = time.perf_counter(), time.thread_time()
    fn()
    return time.thread_time() - c, time.perf_counter() - w


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--batch", type=int, default=256)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    torch.manual_seed(0)
    env = make_env("PickAndPlace", seed=0)
    actor, _, normalizer = make_actor_critic(env)
    states = collect_states(env, actor, args.batch)
    normalizer.update(states)
    attacks = {"ours (closed form, default)": BlackBoxAttack(actor, seed=0),
               "botorch SingleTaskGP, q=1 posterior": BotorchBlackBox(actor, seed=0),
               "botorch SingleTaskGP, joint posterior": BotorchBlackBox(actor, seed=0,
                                                                         joint=True)}
    with torch.no_grad(), botorch_settings.validate_input_scaling(False):
        deltas = {}
        for name, attack in attacks.items():       # warm-up, and the picks of seed 0
            attack.perturb(states)
            deltas[name] = attack.last_delta
        cpu = {k: [] for k in attacks}
        wall = {k: [] for k in attacks}
        for _ in range(args.repeats):              # interleaved
            for name, attack in attacks.items():
                c, w = timed(lambda: attack.perturb(states))
                cpu[name].append(c)
                wall[name].append(w)
        base = next(iter(attacks))
        print(f"PickAndPlace, {args.batch} states, I={attacks[base].iterations}, "
              f"C={attacks[base].n_candidates}, 1 thread, {args.repeats} interleaved repeats")
        print("| surrogate | CPU ms / batch (median) | x ours | wall ms / batch (median) "
              "| x ours |")
        print("| --- | --- | --- | --- | --- |")
        for name in attacks:
            c, w = statistics.median(cpu[name]) * 1e3, statistics.median(wall[name]) * 1e3
            c0, w0 = statistics.median(cpu[base]) * 1e3, statistics.median(wall[base]) * 1e3
            print(f"| {name} | {c:.1f} | {c / c0:.2f} | {w:.1f} | {w / w0:.2f} |")
        d0 = deltas[base]
        for name, d in deltas.items():
            print(f"same picks as ours, {name}: {int((d0 == d).all(-1).sum())} / {len(d0)}")

        # one update: UpperConfidenceBound(model)(X) against model.posterior(X)
        bot = attacks["botorch SingleTaskGP, q=1 posterior"]
        gp = bot.gp
        d = states["observation"].shape[-1]           # both balls active at the default budget
        parts = bot._propose([torch.zeros(args.batch, 1, d)] * 2,
                             torch.zeros(args.batch, dtype=torch.long),
                             torch.arange(args.batch))[0]   # fresh vertex candidates
        X = gp.q1(parts)
        acq = UpperConfidenceBound(gp.model, beta=bot.beta)
        t_acq = statistics.median(timed(lambda: acq(X))[0] for _ in range(5))
        t_post = statistics.median(timed(lambda: gp.model.posterior(X))[0] for _ in range(5))
        mu, var = gp.posterior(parts)
        ours = mu + math.sqrt(bot.beta) * var.clamp_min(0).sqrt()
        err = float((acq(X).T - ours).abs().max())
        print(f"one update: UpperConfidenceBound {t_acq * 1e3:.1f} ms, model.posterior "
              f"{t_post * 1e3:.1f} ms CPU; max |UCB - attack's UCB line| = {err:.1e}")


if __name__ == "__main__":
    main()
