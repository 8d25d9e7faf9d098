# SAC-HER (Haarnoja et al. 2018, automatic entropy tuning + Andrychowicz et al. 2017), Table I.
# Every field of config_td3_her.yaml applies (env, replay, HER, lr_actor = lr_critic = 1e-3,
# gamma 0.98, tau = mu 0.005, eval, the `attack` section every method is tested with), except
# the TD3-specific ones, which SAC ignores: collector.exploration_sigma and
# collector.random_action_prob (SAC explores by sampling its own TanhNormal policy; the
# collector runs the ProbabilisticActor itself, no ExplorationNoise), optim.policy_noise,
# optim.noise_clip and optim.policy_delay (actor, critics and alpha are updated every step);
# optim.action_l2 must stay 0 (it penalises a deterministic actor's action; SAC's is sampled).
#   python recipes/sac_her.py env.task=Push sac.lr_alpha=3e-4
_base_: config_td3_her.yaml
sac:
  lr_alpha: 1.0e-3         # temperature's learning rate (paper: not given; = Table I's l_a, l_c, as SB3 shares one lr)
  alpha_init: 1.0          # initial temperature (TorchRL's and SB3's default)
  min_alpha: 1.0e-4        # clamp of alpha (log-parameterised, like RGCRL's lambda)
  max_alpha: 10.0
  target_entropy: auto     # "auto" = -dim(action) (Haarnoja et al.), or a number
  scale_lb: 0.1            # lower bound of the Gaussian's std before the tanh (TorchRL sota SAC)
