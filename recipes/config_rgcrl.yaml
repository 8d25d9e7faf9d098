# RGCRL (He & Lv 2023, Algorithm 2): TD3-HER's fields plus the robust actor and the mixed attack.
# Every field of config_td3_her.yaml applies; override as usual:
#   python recipes/rgcrl.py env.task=Push attack.delta_a=0.05
_base_: config_td3_her.yaml
rgcac:
  beta: 0.1                # Table I, upper bound of E[f] (Eq. 12)
  lr_lambda: 1.0e-3        # Table I, dual variable's learning rate l_lambda (Eq. 26)
  lambda_init: 1.0         # paper: not given (SAC's alpha_init)
  lambda_min: 1.0e-4       # clamp of lambda (log-parameterised, like SAC's alpha)
  lambda_max: 1.0e+4
attack:                    # the loss-side mixed attack of every learning step (Eq. 3)
  delta_m: 0.002           # L1 budget of ||Delta^m - 1||_1 (calibrated on TD3-HER Reach, docs/RESULTS.md)
  delta_a: 0.002           # L1 budget of ||Delta^a||_1, raw observation units (calibrated likewise)
  omega: 0.1               # Table I, probability of the black-box attack
  whitebox_steps: 10       # J (paper: not given)
  step_rule: normalized    # white-box step: "normalized" (Eq. 8's direction, rate step_size * budget / |grad|_1) | "paper" (literal Eq. 8 with eta)
  step_size: 0.25          # fraction of each budget per white-box step (step_rule=normalized)
  eta: 0.01                # Table I, white-box learning rate on Delta (Eq. 8; step_rule=paper)
  xi: 0.01                 # white-box dual learning rate (Eq. 9; paper: not given)
  blackbox_iterations: 10  # I of Algorithm 1 (paper: not given)
  ucb_beta: 2.0            # UCB exploration weight (paper: not given)
