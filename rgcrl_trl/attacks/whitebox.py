"""White-box attack (paper, Sec. III-A-2): Eq. 5 solved with the policy's gradient.

Solves ``max_Delta f(Delta, s, g, pi)  s.t.  ||Delta - Delta_bar||_1 <= delta`` (Eq. 5) for
every sample of a batch. Three step rules, all ending feasible:

* ``"frank_wolfe"`` [default]: vertex steps. The maximiser of a linear function over an L1
  ball is a vertex (the whole budget on the coordinate of largest ``|grad|``), so each step
  jumps to ``Delta_{j+1} = argmax_{v} <grad f(Delta_j), v>`` per ball (Frank-Wolfe's linear
  oracle with a full step, :meth:`PerturbationSet.vertex_oracle`) and the best iterate is
  returned. For a locally linear policy ``f`` is convex and every step is an ascent.
  ``restarts`` independent random starts per state run as one batch and the best is kept:
  the recipes' ``J = 1`` step from 2 starts is both stronger and cheaper than ten Lagrangian
  steps (strength against the exact vertex optimum, and cost, measured in
  ``docs/attacks.md``, "Strength against cost"; ``benchmarks/attack_frontier.py``).
* ``"jacobian"``: no iteration. The policy's Jacobian w.r.t. ``Delta`` at ``Delta_bar`` (one
  forward, one batched backward) gives every vertex's first-order action change, and the
  vertex of largest linearised ``f`` is picked in closed form
  (:meth:`WhiteBoxAttack._search_jacobian`); ``candidates > 1`` checks the best few with
  ``f``. Exact for a linear policy; on trained Push policies the linear ranking is wrong on
  some states (``docs/attacks.md``, "The frontier on the released policies").
* ``"normalized"`` and ``"paper"``: the paper's Lagrangian method, with one dual variable
  per constraint (``alpha^m`` for the multiplicative ball, ``alpha^a`` for the additive
  one), by ``J`` simultaneous steps

    Delta_{j+1} = Delta_j + eta_j * grad_Delta L(Delta_j, alpha_j)          (Eq. 8, ascent)
    alpha_{j+1} = max(0, alpha_j - xi * grad_alpha L(Delta_j, alpha_j))     (Eq. 9, descent)

  then an exact projection onto the budget. ``"paper"`` is Eq. 6-9 literally (``eta``,
  ``xi`` in raw units); ``"normalized"`` keeps Eq. 8's direction with a per-ball rate.

Choices the paper leaves open (``docs/reproduction.md``; defaults in brackets):

* Sign of the Lagrangian. Eq. 6 as printed, ``L = f + alpha (||Delta - Delta_bar||_1 - delta)``,
  makes ``min_{alpha >= 0}`` of Eq. 7 unbounded below at every feasible ``Delta`` and rewards
  violations in Eq. 8. We use the standard sign for a maximisation,
  ``L = f - alpha (||Delta - Delta_bar||_1 - delta)``, so Eq. 9 reads
  ``alpha <- max(0, alpha + xi (||Delta - Delta_bar||_1 - delta))``: the dual *rises* while the
  constraint is violated and pulls ``Delta`` back (``-alpha sign(Delta - Delta_bar)``).
* Start point [random, uniform inside the budget], every rule: ``grad f`` is undefined at
  ``Delta = Delta_bar`` (``f`` is a norm that is 0 there). ``alpha_0 = 0``.
* Lagrangian step rule (``step_rule="normalized"``, ``step_size=0.25``). Budgets are in raw units, so the
  magnitude of ``grad f`` depends on the task's units, on the block and on the policy's
  normaliser. Measured on Reach (random actor, normaliser fitted on its rollout, feature std
  0.01-0.03, ``delta = (0.05, 0.01)``): ``||grad_{Delta^a} f||_1 ~ 14`` and
  ``||grad_{Delta^m} f||_1 ~ 0.45``, so one Eq. 8 step with ``eta = 0.01`` moves
  ``Delta^a`` by ~14x its budget and ``Delta^m`` by ~0.1x its budget (with an unfitted
  normaliser: ~0.16 and ~0.01, i.e. ~0.16x and ~0.002x). A single raw ``eta`` cannot fit
  both blocks: it either barely moves ``Delta`` or jumps far outside the ball. The default
  keeps the *direction* of Eq. 8 and adapts its learning rate per sample and per block ``b``:
  ``eta_j = step_size * delta_b / ||grad_b L||_1``, i.e. every step moves ``step_size`` of
  the budget (L1) along ``grad L``; the constraint is normalised
  the same way (``||Delta_b - Delta_bar_b||_1 / delta_b - 1``), so ``alpha`` is unitless and
  ``xi = 0.01`` means the same thing for every budget. ``step_rule="paper"`` is Eq. 6-9
  literally, with ``eta = 0.01`` and ``xi = 0.01`` in raw units.
* Iterates are not projected between steps [``project_every_step=False``]; with ``J = 10``
  and ``xi = 0.01`` the dual moves little, so feasibility really comes from the final
  projection (set ``project_every_step=True`` for projected gradient ascent; with
  ``step_size=1.0`` it was 15-65% stronger on untrained policies, see ``docs/attacks.md``).

What it does not do: no restarts and no line search; the Lagrangian rules return the last
(projected) iterate, not the best one seen (the vertex rule returns the best). Gradients are taken w.r.t. ``Delta`` only; the policy's
parameters and their ``.grad`` are never touched.
"""
from __future__ import annotations

import torch

from .base import DeltaAttack

__all__ = ["WhiteBoxAttack"]

STEP_RULES = ("frank_wolfe", "jacobian", "normalized", "paper")


class WhiteBoxAttack(DeltaAttack):
    """Eq. 5-9 white-box attack (see the module docstring for the step rule).

    Args:
        policy, delta_m, delta_a: see :class:`~rgcrl_trl.attacks.base.DeltaAttack`.
        steps: ``J`` (default 2).
        eta: ``eta`` of Eq. 8 for ``step_rule="paper"`` (default 0.01, Table I).
        xi: ``xi`` of Eq. 9 (default 0.01).
        step_rule: ``"frank_wolfe"`` (default), ``"normalized"`` or ``"paper"``.
        step_size: L1 length of a step as a fraction of the budget (``"normalized"`` only).
        project_every_step: project after every step (default False: only at the end).
        random_start: uniform start inside the budget (default True); else ``Delta_bar``.
        restarts: independent random starts per state, the best kept (vertex rule only;
            default 1).
        candidates: ``"jacobian"`` rule only: the ``K`` best linearised vertices checked
            with ``f`` (default 1: the linear optimum, ``f`` not evaluated).

    After a call, ``last_alpha`` holds the final duals, shape ``(N, 2 * n_keys)`` (``None``
    for the vertex rule, which has no dual).

    Example:
        >>> attack = WhiteBoxAttack(actor, delta_m=0.05, delta_a=0.01, seed=0)  # doctest: +SKIP
        >>> with torch.no_grad():                                                # doctest: +SKIP
        ...     td = attack(batch)   # batch["observation_perturbed"] is s~
    """

    def __init__(self, policy, delta_m: float = 0.05, delta_a: float = 0.01, *,
                 steps: int = 2, eta: float = 0.01, xi: float = 0.01,
                 step_rule: str = "frank_wolfe", step_size: float = 0.25,
                 project_every_step: bool = False, random_start: bool = True,
                 restarts: int = 1, candidates: int = 1, **kwargs):
        super().__init__(policy, delta_m, delta_a, **kwargs)
        if not (isinstance(candidates, int) and candidates >= 1):
            raise ValueError(f"candidates must be an int >= 1, got {candidates!r}")
        if not (isinstance(steps, int) and steps >= 0):
            raise ValueError(f"steps must be an int >= 0, got {steps!r}")
        if not (isinstance(restarts, int) and restarts >= 1):
            raise ValueError(f"restarts must be an int >= 1, got {restarts!r}")
        if step_rule not in STEP_RULES:
            raise ValueError(f"step_rule must be one of {STEP_RULES}, got {step_rule!r}")
        for name, v in (("eta", eta), ("xi", xi), ("step_size", step_size)):
            if not (float(v) >= 0 and float(v) < float("inf")):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        self.steps, self.eta, self.xi = steps, float(eta), float(xi)
        self.step_rule, self.step_size = step_rule, float(step_size)
        self.project_every_step, self.random_start = bool(project_every_step), bool(random_start)
        self.restarts, self.candidates = restarts, candidates
        self.last_alpha: torch.Tensor | None = None

    @property
    def needs_clean_action(self) -> bool:
        # the Jacobian rule's own forward at Delta_bar is pi(s||g): no separate clean forward
        return self.step_rule != "jacobian"

    def _search(self, flat, obs, clean_action, dims):
        if self.step_rule == "frank_wolfe":
            return self._search_frank_wolfe(flat, obs, clean_action, dims)
        if self.step_rule == "jacobian":
            return self._search_jacobian(flat, obs, clean_action, dims)
        P, n, dev = self.perturbation, flat.shape[0], flat.device
        radii = P.radii(dims, dev)                    # (n_blocks,)
        active = radii > 0
        safe_r = torch.where(active, radii, torch.ones_like(radii))
        active_vec = P.block_expand(active.float().expand(n, -1), dims)
        normalized = self.step_rule == "normalized"
        delta = (P.sample(n, dims, generator=self.generator, device=dev) if self.random_start
                 else P.zeros(n, dims, device=dev))
        alpha = torch.zeros(n, radii.numel(), device=dev)
        for _ in range(self.steps):
            d = delta.detach().requires_grad_(True)
            f = self._f(flat, obs, d, dims, clean_action)
            (grad_f,) = torch.autograd.grad(f.sum(), d)
            with torch.no_grad():
                norms = P.norms(d, dims)
                if normalized:   # constraint ||Delta_b - Delta_bar_b||_1 / delta_b - 1 <= 0
                    g = torch.where(active, norms / safe_r - 1, torch.zeros_like(norms))
                    dg = P.block_expand(alpha / safe_r, dims) * torch.sign(d)
                else:            # constraint ||Delta_b - Delta_bar_b||_1 - delta_b <= 0
                    g = torch.where(active, norms - radii, torch.zeros_like(norms))
                    dg = P.block_expand(alpha, dims) * torch.sign(d)
                grad_L = grad_f - dg                              # L = f - alpha * g   (Eq. 6)
                if normalized:
                    gn = P.block_expand(P.block_sum(grad_L.abs(), dims).clamp_min(1e-20), dims)
                    lr = self.step_size * P.radius_vector(dims, dev) / gn
                else:
                    lr = self.eta
                delta = d.detach() + lr * grad_L * active_vec      # Eq. 8 (ascent)
                alpha = (alpha + self.xi * g).clamp_min(0)          # Eq. 9: alpha - xi dL/dalpha
                if self.project_every_step:
                    delta = P.project(delta, dims)
        self.last_alpha = alpha
        return P.project(delta.detach(), dims)

    def _search_frank_wolfe(self, flat, obs, clean_action, dims):
        """Vertex steps: ``Delta_{j+1} = argmax_{v in vertices} <grad f(Delta_j), v>``.

        The linear maximiser over an L1 ball is the vertex with the whole budget on the
        coordinate of largest ``|grad|``, with its sign (Frank-Wolfe's linear oracle, taken
        with a full step). For a convex ``f`` (Eq. 4 of a linear policy) every step is an
        ascent, ``f(v) >= f(Delta_j) + <grad, v - Delta_j> >= f(Delta_j)``; on a network the
        best iterate is kept. ``J`` gradients and one forward pass; always feasible.
        """
        P, n, dev, R = self.perturbation, flat.shape[0], flat.device, self.restarts
        if R > 1:   # R independent starts per state, run as one batch of R * N rows
            flat = torch.cat([flat] * R)
            obs = {k: v.repeat(R, 1) for k, v in obs.items()}
            clean_action = clean_action.repeat(R, 1)
        delta = (P.sample(n * R, dims, generator=self.generator, device=dev)
                 if self.random_start else P.zeros(n * R, dims, device=dev))
        best, best_f = delta, torch.full((n * R,), -1.0, device=dev)
        for _ in range(self.steps):
            d = delta.detach().requires_grad_(True)
            f = self._f(flat, obs, d, dims, clean_action)
            (grad_f,) = torch.autograd.grad(f.sum(), d)
            with torch.no_grad():
                better = f > best_f
                best = torch.where(better.unsqueeze(-1), d, best)
                best_f = torch.where(better, f, best_f)
                delta = P.vertex_oracle(grad_f, dims)   # the linear oracle, per ball
        with torch.no_grad():
            f = self._f(flat, obs, delta, dims, clean_action)
            better = f > best_f
            best = torch.where(better.unsqueeze(-1), delta, best)
            if R > 1:   # the best start of each state
                best_f = torch.where(better, f, best_f)
                i = best_f.reshape(R, n).argmax(0)
                best = best.reshape(R, n, -1)[i, torch.arange(n, device=dev)]
        self.last_alpha = None
        return P.project(best.detach(), dims)

    def _search_jacobian(self, flat, obs, clean_action, dims):
        """The exact maximiser of the linearised ``f`` over the vertices of the set.

        One forward at ``Delta_bar`` and one batched backward give the policy's Jacobian
        ``J = d pi / d Delta`` (``A`` vector-Jacobian products, ``A`` the action size). A
        vertex puts ``+-r_b`` on one coordinate ``i_b`` of every ball ``b``, so the linearised
        action change is ``u = sum_b sigma_b r_b J[:, i_b]`` and ``f ~ ||u||``: with one or two
        active balls (one perturbed key) every ``(i_1, i_2, sign)`` is scored in closed form,
        ``|c_1|^2 + |c_2|^2 + 2 |c_1 . c_2|`` (a batched Gram product), and the best is exact
        for the linearised problem; with more balls, block-coordinate ascent (3 sweeps). With
        ``candidates = K > 1`` the ``K`` best vertices are checked with ``f`` itself (one
        forward of ``K N`` rows) and the best is kept; ``K = 1`` returns the linear optimum
        without evaluating ``f``. No random start, no step size; always feasible.
        """
        P, n, dev = self.perturbation, flat.shape[0], flat.device
        balls = [b for b in P.blocks(dims) if b.radius > 0]
        K = self.candidates
        if K > 1 and len(balls) > 2:
            raise ValueError(f"candidates={K} > 1 needs at most two active balls (one perturbed "
                             f"key); got {len(balls)}")
        zero = P.zeros(n, dims, device=dev).requires_grad_(True)
        action = self.objective.action(flat, P.apply(obs, zero, dims))           # (N, A)
        a_dim = action.shape[-1]
        basis = torch.eye(a_dim, device=dev, dtype=action.dtype).unsqueeze(1).expand(
            a_dim, n, a_dim)
        (jac,) = torch.autograd.grad(action, zero, basis, is_grads_batched=True)  # (A, N, size)
        with torch.no_grad():
            # the action change of the vertex +r_b e_i of ball b: (N, d_b, A)
            cols = [jac[..., b.start:b.stop].permute(1, 2, 0) * b.radius for b in balls]
            index, sign = _linear_vertices(cols, K)                  # per ball, (N, K) each
            delta = torch.zeros(n, K, P.size(dims), device=dev, dtype=zero.dtype)
            for b, i, s in zip(balls, index, sign):
                delta[..., b.start:b.stop].scatter_(-1, i.unsqueeze(-1),
                                                    (s * b.radius).unsqueeze(-1))
            if K == 1:
                return delta[:, 0]
            if clean_action is None:
                clean_action = action.detach()
            big = flat.unsqueeze(1).expand(n, K).reshape(n * K)
            big_obs = {k: v.unsqueeze(1).expand(n, K, v.shape[-1]).reshape(n * K, -1)
                       for k, v in obs.items()}
            ca = clean_action.unsqueeze(1).expand(n, K, a_dim).reshape(n * K, a_dim)
            f = self._f(big, big_obs, delta.reshape(n * K, -1), dims, ca).reshape(n, K)
            return delta[torch.arange(n, device=dev), f.argmax(-1)]


def _linear_vertices(cols: list[torch.Tensor], k: int):
    """The ``k`` vertices of largest ``||sum_b sigma_b cols_b[i_b]||`` (see
    :meth:`WhiteBoxAttack._search_jacobian`): per ball, the coordinate ``(N, k)`` and the sign
    ``(N, k)``. ``cols`` are ``(N, d_b, A)``; exact for one or two balls."""
    n = cols[0].shape[0]
    if len(cols) == 1:      # +-c_i have the same norm: both signs of each coordinate, ranked
        score = cols[0].square().sum(-1).repeat_interleave(2, -1)           # (N, 2 d)
        top = score.topk(min(k, score.shape[-1]), -1).indices
        return [top // 2], [1.0 - 2.0 * (top % 2)]
    if len(cols) == 2:
        c1, c2 = cols
        d2 = c2.shape[1]
        gram = c1 @ c2.transpose(-1, -2)                                     # (N, d1, d2)
        base = c1.square().sum(-1).unsqueeze(-1) + c2.square().sum(-1).unsqueeze(-2)
        score = torch.stack([base + 2 * gram, base - 2 * gram], -1)          # sigma_2 = +-1
        top = score.reshape(n, -1).topk(min(k, score[0].numel()), -1).indices
        pair, flip = top // 2, top % 2
        return [pair // d2, pair % d2], [torch.ones_like(top, dtype=c1.dtype),
                                          1.0 - 2.0 * flip]
    # block-coordinate ascent: ball by ball, the best vertex given the others' sum
    index = [torch.zeros(n, dtype=torch.long, device=cols[0].device) for _ in cols]
    sign = [torch.zeros(n, dtype=cols[0].dtype, device=cols[0].device) for _ in cols]
    rows = torch.arange(n, device=cols[0].device)
    total = torch.zeros_like(cols[0][:, 0])
    for _ in range(3):
        for b, c in enumerate(cols):
            rest = total - sign[b].unsqueeze(-1) * c[rows, index[b]]
            dot = (c @ rest.unsqueeze(-1)).squeeze(-1)                       # (N, d_b)
            index[b] = (c.square().sum(-1) + 2 * dot.abs()).argmax(-1)
            sign[b] = torch.where(dot[rows, index[b]] < 0, -1.0, 1.0).to(c.dtype)
            total = rest + sign[b].unsqueeze(-1) * c[rows, index[b]]
    return [i.unsqueeze(-1) for i in index], [s.unsqueeze(-1) for s in sign]
