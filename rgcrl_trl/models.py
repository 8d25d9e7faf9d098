"""Goal-conditioned actor and critics (paper, Sec. III-D and Table I: 2 x 256 ReLU).

* actor ``pi(s || g)``: reads ``observation`` and ``desired_goal``, writes ``action``;
  deterministic, tanh-bounded and rescaled to the action spec's box.
* critic ``Q(s, a, g)``: reads ``observation``, ``desired_goal`` and ``action``, writes
  ``state_action_value``. Twin critics are made by the losses (TorchRL's ``TD3Loss`` and
  ``SACLoss`` stack ``num_qvalue_nets`` independently initialised copies of one critic).

Input normalisation lives *inside* the networks (:class:`InputNormalizer`, running mean/std
clipped to +-5 as in the original HER code), so every module outside them, the observation
attacks in particular, sees raw observations in the env's units. The normaliser is shared
by reference between actor and critics and deliberately *not* registered as a submodule:
TorchRL losses copy a module's parameters and buffers into target networks, and a target
critic that polyak-averages stale statistics would normalise its input differently from
the critic. Save it explicitly (``normalizer.state_dict()``); the recipes' checkpoints do.
It is not moved by ``.to(device)`` of the networks either.

Example:
    >>> from rgcrl_trl.envs import make_env
    >>> env = make_env("Reach", seed=0)
    >>> actor, critic, normalizer = make_actor_critic(env)
    >>> td = actor(env.reset())
    >>> td["action"].shape
    torch.Size([3])
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torch import nn
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import MLP

HIDDEN = (256, 256)  # Table I


class RunningNorm(nn.Module):
    """Running mean / std of a feature vector; ``forward`` returns ``clip((x - mean) / std)``.

    Statistics are kept in float64 and merged batch-wise (Chan et al.'s parallel update), so
    the result does not depend on how the data was split into updates.
    """

    def __init__(self, dim: int, clip: float = 5.0, eps: float = 1e-2):
        super().__init__()
        self.clip = float(clip)
        self.eps = float(eps)
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))
        self.register_buffer("mean", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("m2", torch.zeros(dim, dtype=torch.float64))
        self.register_buffer("_mean32", torch.zeros(dim))
        self.register_buffer("_std32", torch.ones(dim))

    @torch.no_grad()
    def update(self, x: torch.Tensor) -> None:
        x = x.reshape(-1, self.mean.numel()).to(torch.float64)
        if not torch.isfinite(x).all():
            raise ValueError("RunningNorm.update: non-finite values in the input")
        n = x.shape[0]
        if n == 0:
            return
        batch_mean = x.mean(0)
        batch_m2 = ((x - batch_mean) ** 2).sum(0)
        total = self.count + n
        delta = batch_mean - self.mean
        self.mean += delta * n / total
        self.m2 += batch_m2 + delta**2 * self.count * n / total
        self.count.copy_(total)
        self._mean32.copy_(self.mean)
        self._std32.copy_((self.m2 / self.count).sqrt().clamp_min(self.eps))

    @property
    def std(self) -> torch.Tensor:
        return self._std32

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return ((x - self._mean32) / self._std32).clamp(-self.clip, self.clip)


class InputNormalizer(nn.Module):
    """Running normalisers for ``observation`` and ``desired_goal``, shared by all networks.

    ``update(tensordict)`` folds a batch of collected data into the statistics (the recipes
    call it on every new episode, before the learning steps).
    """

    def __init__(self, obs_dim: int, goal_dim: int, clip: float = 5.0, eps: float = 1e-2,
                 obs_key="observation", goal_key="desired_goal"):
        super().__init__()
        self.obs = RunningNorm(obs_dim, clip, eps)
        self.goal = RunningNorm(goal_dim, clip, eps)
        self.obs_key, self.goal_key = obs_key, goal_key

    @torch.no_grad()
    def update(self, tensordict: TensorDictBase) -> None:
        self.obs.update(tensordict.get(self.obs_key))
        self.goal.update(tensordict.get(self.goal_key))

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.obs(obs), self.goal(goal)


def actor_head(mlp_out: torch.Tensor, scale: torch.Tensor, bias: torch.Tensor) -> torch.Tensor:
    """``scale * tanh(mlp_out) + bias``: the actor's output squashed into the action box."""
    return torch.tanh(mlp_out) * scale + bias


def critic_input(obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor,
                 inv_scale: torch.Tensor) -> torch.Tensor:
    """``[s, g, a / scale]``: the critic's input (normalised s and g; ``obs`` and ``goal`` may
    carry a leading critic dimension that ``action`` has too)."""
    return torch.cat([obs, goal, action * inv_scale], -1)


class GoalConditionedActorNet(nn.Module):
    """``a = scale * tanh(MLP([norm(s), norm(g)])) + bias`` (deterministic policy)."""

    def __init__(self, obs_dim, goal_dim, action_low, action_high, normalizer=None,
                 hidden=HIDDEN):
        super().__init__()
        self.__dict__["normalizer"] = normalizer  # shared, not registered (module docstring)
        self.mlp = MLP(in_features=obs_dim + goal_dim, out_features=action_low.numel(),
                       num_cells=list(hidden), activation_class=nn.ReLU)
        self.register_buffer("scale", (action_high - action_low) / 2)
        self.register_buffer("bias", (action_high + action_low) / 2)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
        if self.normalizer is not None:
            obs, goal = self.normalizer(obs, goal)
        return actor_head(self.mlp(torch.cat([obs, goal], -1)), self.scale, self.bias)


class GoalConditionedCriticNet(nn.Module):
    """``Q(s, a, g) = MLP([norm(s), norm(g), a / scale])``."""

    def __init__(self, obs_dim, goal_dim, action_low, action_high, normalizer=None,
                 hidden=HIDDEN):
        super().__init__()
        self.__dict__["normalizer"] = normalizer
        self.mlp = MLP(in_features=obs_dim + goal_dim + action_low.numel(), out_features=1,
                       num_cells=list(hidden), activation_class=nn.ReLU)
        self.register_buffer("inv_scale", 2 / (action_high - action_low))

    def forward(self, obs: torch.Tensor, goal: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        if self.normalizer is not None:
            obs, goal = self.normalizer(obs, goal)
        return self.mlp(critic_input(obs, goal, action, self.inv_scale))


def _dims(env, obs_key, goal_key, action_key):
    spec = env.observation_spec
    obs_dim = spec[obs_key].shape[-1]
    goal_dim = spec[goal_key].shape[-1]
    aspec = env.full_action_spec[action_key]
    low = torch.as_tensor(aspec.space.low, dtype=torch.float32).reshape(-1)
    high = torch.as_tensor(aspec.space.high, dtype=torch.float32).reshape(-1)
    return obs_dim, goal_dim, low, high


def model_hidden(cfg) -> tuple[int, ...]:
    """The hidden layer sizes of a run's actor and critics, from its config (a DictConfig or
    the plain dict a checkpoint holds): ``model.hidden``, or Table I's :data:`HIDDEN` for a
    config written before the field existed."""
    model = cfg.get("model")
    return tuple(int(n) for n in model["hidden"]) if model else HIDDEN


def make_actor_critic(env, *, hidden=HIDDEN, normalize: bool = True, clip: float = 5.0,
                      obs_key="observation", goal_key="desired_goal", action_key="action"):
    """Build ``(actor, critic, normalizer)`` from the env's specs.

    ``normalizer`` is ``None`` when ``normalize=False``. ``actor.spec`` is not set; the action
    bounds are baked into the tanh rescaling.
    """
    obs_dim, goal_dim, low, high = _dims(env, obs_key, goal_key, action_key)
    normalizer = InputNormalizer(obs_dim, goal_dim, clip, obs_key=obs_key,
                                 goal_key=goal_key) if normalize else None
    actor = TensorDictModule(
        GoalConditionedActorNet(obs_dim, goal_dim, low, high, normalizer, hidden),
        in_keys=[obs_key, goal_key], out_keys=[action_key])
    critic = TensorDictModule(
        GoalConditionedCriticNet(obs_dim, goal_dim, low, high, normalizer, hidden),
        in_keys=[obs_key, goal_key, action_key], out_keys=["state_action_value"])
    return actor, critic, normalizer


class ExplorationNoise(TensorDictModuleBase):
    """Behaviour-policy noise for the collector: Gaussian on the action, plus uniform actions.

    ``a <- clip(a + sigma * scale * N(0, I))``, then with probability ``random_prob`` the
    action is replaced by a uniform draw from the action box (the exploration of the original
    HER code). Acts only when TorchRL's exploration type is ``RANDOM`` (collectors' default),
    so a policy wrapped with it is deterministic under ``set_exploration_type(DETERMINISTIC)``.
    """

    def __init__(self, action_low: torch.Tensor, action_high: torch.Tensor, sigma: float = 0.2,
                 random_prob: float = 0.3, action_key="action"):
        super().__init__()
        if sigma < 0:
            raise ValueError(f"exploration sigma must be >= 0, got {sigma!r}")
        if not 0.0 <= random_prob <= 1.0:
            raise ValueError(f"random_prob must be in [0, 1], got {random_prob!r}")
        self.in_keys = [action_key]
        self.out_keys = [action_key]
        self.action_key = action_key
        self.sigma, self.random_prob = float(sigma), float(random_prob)
        self.register_buffer("low", action_low.clone())
        self.register_buffer("high", action_high.clone())

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return tensordict
        a = tensordict.get(self.action_key)
        half = (self.high - self.low) / 2
        a = torch.minimum(torch.maximum(a + self.sigma * half * torch.randn_like(a), self.low),
                          self.high)
        if self.random_prob > 0:
            uniform = self.low + (self.high - self.low) * torch.rand_like(a)
            pick = torch.rand(a.shape[:-1] + (1,), device=a.device) < self.random_prob
            a = torch.where(pick, uniform, a)
        tensordict.set(self.action_key, a)
        return tensordict


def make_exploration_policy(actor, env, sigma: float = 0.2, random_prob: float = 0.3,
                            action_key="action"):
    """``TensorDictSequential(actor, ExplorationNoise)`` for the collector."""
    _, _, low, high = _dims(env, "observation", "desired_goal", action_key)
    return TensorDictSequential(actor, ExplorationNoise(low, high, sigma, random_prob, action_key))


class GoalConditionedGaussianNet(nn.Module):
    """``(loc, scale) = NormalParamExtractor(MLP([norm(s), norm(g)]))``: the pre-tanh Gaussian
    of a stochastic (SAC) policy, on the same shared normaliser as the other networks."""

    def __init__(self, obs_dim, goal_dim, action_dim, normalizer=None, hidden=HIDDEN,
                 scale_mapping: str = "biased_softplus_1.0", scale_lb: float = 0.1):
        super().__init__()
        from torchrl.modules import NormalParamExtractor

        self.__dict__["normalizer"] = normalizer  # shared, not registered (module docstring)
        self.mlp = MLP(in_features=obs_dim + goal_dim, out_features=2 * action_dim,
                       num_cells=list(hidden), activation_class=nn.ReLU)
        self.extractor = NormalParamExtractor(scale_mapping=scale_mapping, scale_lb=scale_lb)

    def forward(self, obs: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        if self.normalizer is not None:
            obs, goal = self.normalizer(obs, goal)
        return self.extractor(self.mlp(torch.cat([obs, goal], -1)))


def make_sac_actor(env, normalizer=None, *, hidden=HIDDEN, scale_lb: float = 0.1,
                   obs_key="observation", goal_key="desired_goal", action_key="action"):
    """Goal-conditioned stochastic actor for SAC: a ``ProbabilisticActor`` with a ``TanhNormal``
    over the env's action box, reading ``observation`` + ``desired_goal`` through
    ``normalizer`` (pass the one of :func:`make_actor_critic`, so actor and critics share it).

    Writes ``loc``, ``scale`` and ``action``. Under ``ExplorationType.RANDOM`` (the collector's
    default, and the module's default) the action is a sample; under ``DETERMINISTIC``
    (evaluation, and every attack's :class:`~rgcrl_trl.attacks.objective.PolicyDivergence`)
    it is ``TanhNormal.deterministic_sample``: the Gaussian's mean pushed through the tanh and
    the affine map to ``[low, high]``, always inside the box. Scale: torchrl's sota SAC
    defaults (``biased_softplus_1.0``, lower bound ``scale_lb`` = 0.1).

    What it does not do: no log-probability is written (``SACLoss`` recomputes it from the
    distribution), and the deterministic action is not the TanhNormal's exact mode (that has
    no closed form; ``tanh(mean)`` is the usual SAC test-time action).
    """
    from torchrl.modules import ProbabilisticActor, TanhNormal

    obs_dim, goal_dim, low, high = _dims(env, obs_key, goal_key, action_key)
    net = TensorDictModule(
        GoalConditionedGaussianNet(obs_dim, goal_dim, low.numel(), normalizer, hidden,
                                   scale_lb=scale_lb),
        in_keys=[obs_key, goal_key], out_keys=["loc", "scale"])
    return ProbabilisticActor(
        net, in_keys=["loc", "scale"], out_keys=[action_key],
        spec=env.full_action_spec[action_key], distribution_class=TanhNormal,
        distribution_kwargs={"low": low, "high": high, "tanh_loc": False},
        default_interaction_type=ExplorationType.RANDOM)


# ------------------------------------------------------------------ stacked (twin) critics
# TorchRL's TD3Loss keeps its num_qvalue_nets critics as one parameter TensorDict whose
# tensors carry a leading critic dimension ([Z, out, in] weights) and evaluates them with a
# vmap over the TensorDict module. On the project's Linear/ReLU MLPs the same values are one
# batched matrix product per layer on those stacked tensors (``baddbmm``), with no TensorDict
# built per call: the losses in rgcrl_trl.objectives call these two functions.
def mlp_weights(params: TensorDictBase, mlp: nn.Module, prefix: tuple = ()) -> list | None:
    """``[(weight, bias, relu_after), ...]`` of a ``Linear``/``ReLU`` Sequential (torchrl's
    ``MLP``), the tensors read from ``params`` under ``prefix`` (so the optimiser's own
    tensors, stacked or not); ``None`` if the MLP holds any other layer."""
    layers: list[list] = []
    for name, m in mlp.named_children():
        if isinstance(m, nn.Linear) and m.bias is not None:
            layers.append([params.get((*prefix, name, "weight")),
                           params.get((*prefix, name, "bias")), False])
        elif isinstance(m, nn.ReLU) and layers and not layers[-1][2]:
            layers[-1][2] = True
        else:
            return None
    return [tuple(layer) for layer in layers] or None


def mlp_apply(x: torch.Tensor, layers) -> torch.Tensor:
    """The MLP of :func:`mlp_weights` on ``x``: ``[*B, in] -> [*B, out]`` with ``[out, in]``
    weights, or ``[Z, *B, in] -> [Z, *B, out]`` with stacked ``[Z, out, in]`` ones (all Z
    critics at once); ``*B`` is any number of batch dims."""
    stacked = layers[0][0].dim() == 3
    lead = x.shape[:-1]
    if x.dim() != 2 + stacked:      # addmm / baddbmm take exactly one batch dim
        x = x.reshape(*lead[:stacked], -1, x.shape[-1])
    for w, b, relu in layers:
        if w.dim() == 2:
            x = torch.addmm(b, x, w.t())           # what F.linear runs for a 2-D input
        else:
            x = torch.baddbmm(b.unsqueeze(-2), x, w.transpose(-1, -2))
        if relu:
            x = torch.relu(x)
    return x.reshape(*lead, x.shape[-1])
