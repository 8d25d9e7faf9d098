# The "tuned" training protocol: `python recipes/<method>.py protocol=tuned ...`.
# It is merged onto the recipe's own config (the paper protocol, Table I) for every method
# alike, before the command line's overrides; a section a method does not have is skipped.
# Each setting is a candidate of the screening study (docs/tuned.md), with its source.
optim:
  gamma: 0.95              # rl-zoo tqc.yml (PandaPickAndPlace) and the HER code's 0.98 -> 0.95 for 50-step Fetch tasks
  tau: 0.05                # rl-zoo tqc.yml; the HER code's polyak 0.95
  action_l2: 1.0           # the HER code's action_l2 (keeps a deterministic actor off the tanh bounds)
replay:
  batch_size: 1024         # larger batches, fewer steps: the same gradient samples per env step at a
collector:                 # lower cost per sample (docs/benchmarks.md)
  learning_steps: 12       # 12 x 1024 per 50-step episode = 246 samples per env step (paper protocol: 256)
skip_for:                  # settings a method does not have, left at its own config's value
  sac_her: [optim.action_l2]   # the penalty keeps a deterministic actor off the tanh bounds; SAC's actor
                               # is stochastic and its entropy term does that
