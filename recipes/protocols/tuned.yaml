# The "tuned" training protocol: `python recipes/<method>.py protocol=tuned ...`.
# It is merged onto the recipe's own config (the paper protocol, Table I) for every method
# alike, before the command line's overrides; a section a method does not have is skipped.
# Each setting is a candidate of the screening study (docs/tuned.md), with its source.
optim:
  gamma: 0.95              # rl-zoo tqc.yml (PandaPickAndPlace) and the HER code's 0.98 -> 0.95 for 50-step Fetch tasks
  tau: 0.05                # rl-zoo tqc.yml; the HER code's polyak 0.95
  action_l2: 1.0           # the HER code's action_l2 (keeps a deterministic actor off the tanh bounds)
replay:
  batch_size: 2048         # rl-zoo's batch; 2048 x 3 per 50-step episode = 123 gradient samples per env step
collector:                 # (paper protocol: 256); it learned PickAndPlace as well as 1024 x 12 (docs/tuned.md)
  learning_steps: 3        # at 2.5x the wall-clock rate (docs/benchmarks_overlap.md)
  overlap: true            # collection in a worker process, one episode of policy lag (rgcrl_trl/collection.py)
eval:
  every_epochs: 2          # the per-epoch test (10 clean + 10 attacked episodes) took 23-29 % of a run's wall time
                           # (summary.json's eval_time_s); it changes nothing that is learned (tests/test_fast_recipe.py)
skip_for:                  # settings a method does not have, left at its own config's value
  sac_her: [optim.action_l2]   # the penalty keeps a deterministic actor off the tanh bounds; SAC's actor
                               # is stochastic and its entropy term does that
  adversary: [collector.overlap]   # its env wraps the victim: collected in-process
