# RGCRL (He & Lv 2023, Algorithm 2): TD3-HER's fields plus the robust actor; it also trains
# against the `attack` section of config_td3_her.yaml (the mixed attack every method is tested with).
# Every field of config_td3_her.yaml applies; override as usual:
#   python recipes/rgcrl.py env.task=Push attack.delta_a=0.05
_base_: config_td3_her.yaml
rgcac:
  beta: 0.015              # upper bound of E[f] (Eq. 12). Table I says 0.1, but at the calibrated budget
                           # TD3-HER's f is already near 0.1, so 0.1 never binds and lambda decays to 0
                           # (docs/results.md, "Ablations on Reach"); 0.015 binds (a deviation)
  lr_lambda: 1.0e-3        # Table I, dual variable's learning rate l_lambda (Eq. 26); 0: lambda stays at lambda_init
                           # (no dual step: a plain robustness regulariser, the SA-style ablation)
  lambda_init: 1.0         # paper: not given (SAC's alpha_init)
  lambda_min: 1.0e-4       # clamp of lambda (log-parameterised, like SAC's alpha)
  lambda_max: 1.0e+4
  robust_goals: all        # where f is averaged (Eq. 25-26): all = the whole HER batch (paper, Eq. 10-11) | desired =
                           # only transitions that kept their own goal (experimental; docs/results.md)
  train_attack: mixed      # the loss-side attack RGCRL trains against, any attack of the zoo built from the
                           # `attack` section (paper: mixed, Eq. 3; e.g. random = uniform noise of the same budget, an ablation)
