# RDDPG-HER (Pattanaik et al. 2018: DDPG trained on adversarial observations, + HER), Table I.
# Every field of config_td3_her.yaml applies (env, replay, HER, lr_actor = lr_critic = 1e-3,
# gamma 0.98, the exploration noise of TD3-HER, eval, and the `attack` section: the same L1
# budget delta_m, delta_a that every method is tested with is the budget RDDPG trains against),
# except optim.policy_noise, optim.noise_clip and optim.policy_delay, which DDPG ignores: it
# updates actor and critic every step, without target policy smoothing (Table I lists
# c = 0.2 for RDDPG-HER too; TorchRL's DDPGLoss, like Pattanaik et al.'s DDPG, has no such term).
# Targets: Table I says "N/A" for RDDPG's mu; we keep DDPG's target actor and critic with
# SoftUpdate tau = optim.tau = 0.005 (Lillicrap et al.'s 0.001 is slower; 0.005 = every method's).
#   python recipes/rddpg_her.py env.task=Push rddpg.adv_prob=0.3
_base_: config_td3_her.yaml
rddpg:
  adv_prob: 0.5            # share of each training batch whose observation is replaced by the attacked one (paper: not given)
  attack_steps: 5          # descent steps of the critic attack (paper: not given); 5 x 128 states ~ 1/4 the cost of 10 x 256
  attack_step_rule: normalized  # critic attack's step: "normalized" (attack.step_size of the budget per step) | "paper"
                           # (plain gradient step with attack.eta = 0.01, Table I's attacker learning rate); kept
                           # apart from attack.step_rule, whose default (the white-box's vertex rule) it does not offer
