# A learned adversary (SA-MDP's optimal adversary) against a frozen victim: TD3 on the
# adversary's MDP (rgcrl_trl.attacks.learned.AdversaryMDP). Every field of config_td3_her.yaml
# applies, with these changes:
#   python recipes/adversary.py adversary.victim=models/Reach/td3_her_s0.pt collector.epochs=10
_base_: config_td3_her.yaml
adversary:
  victim: ""               # the victim: a released policy (models/...) or a run's checkpoint.pt / state.pt (required)
  budget_scale: 1.0        # multiple of the attack section's delta_m, delta_a the adversary may use
  reward: failure          # failure: +1 per step the victim is off the goal (sparse); distance: the victim's
                           # distance to the goal / the success threshold (shaped, dense: for victims that never fail);
                           # divergence: failure + divergence_weight * f, the victim's Eq. 4 divergence at the step
  divergence_weight: 10.0  # weight of f in reward=divergence (f at 1x is about 0.01-0.1 on these tasks)
  output_map: project      # how the adversary's u in [-1,1]^2d becomes Delta: project (r*u projected onto each L1 ball) |
                           # sharpen (the radius shared in proportion to |u_i|^sharpness: vertices, the maximisers, are easy to reach) |
                           # director (PA-AD: u in [-1,1]^A is a direction in the victim's action space; Delta is the vertex
                           # that moves the victim's action furthest along u, from the victim's gradient)
  sharpness: 8.0           # the power p of output_map=sharpen
replay:
  relabel_ratio: 0.0       # no hindsight relabelling: a relabelled goal would change the victim's task
eval:
  attacked: false          # the evaluation is the victim's success under this adversary (eval/success_rate)
