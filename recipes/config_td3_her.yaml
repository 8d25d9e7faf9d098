# TD3-HER (Fujimoto et al. 2018 + Andrychowicz et al. 2017), hyper-parameters of Table I.
# Override any field on the command line:  python recipes/td3_her.py env.task=Push collector.epochs=200
protocol: paper            # training protocol: "paper" (Table I, these defaults) | "tuned" (recipes/protocols/tuned.yaml,
                           # applied on top of these defaults, before the command line's overrides)
env:
  task: Reach              # "Reach" | "Push" | "PickAndPlace" | any panda-gym id
  episode_steps: 50        # fixed episode length (paper: 50); success does not end an episode
  seed: 0                  # seeds torch, the simulator and the evaluation env (seed + 10000)
  grasp_start: 0.0         # share of training episodes that start with the cube grasped (PickAndPlace only;
                           # HER paper Sec. 4.1's curriculum, a departure from this paper; test episodes never do)
collector:
  epochs: 10               # paper: Reach 10, Push 200, PickAndPlace 800
  episodes_per_epoch: 50   # paper: 1 epoch = 50 episodes
  learning_steps: 50       # L, learning steps after each episode (paper: not given; 50 = one per env step)
  exploration_sigma: 0.2   # Gaussian action noise, in units of half the action range (HER code's 0.2)
  random_action_prob: 0.3  # probability of a uniform random action (HER code's random_eps)
  overlap: false           # true: collect in a worker process while the learner learns, the policy synced between
                           # episodes with a lag of one episode (rgcrl_trl/collection.py); exact resume kept
replay:
  buffer_transitions: 1000000  # Table I: 1e6 transitions (= 20000 episodes of 50 steps)
  batch_size: 256          # Table I
  her_strategy: future     # "future" | "final" | "episode"
  relabel_ratio: 0.8       # share of relabelled goals (k = 4)
  refill_transitions: 25000  # after a resume from a portable state (replay buffer dropped): env steps collected
                           # with the restored policy before learning goes on (0: learn from the first episode on,
                           # which made a late run forget, docs/results.md); no effect on a run that kept its buffer
optim:
  lr_actor: 1.0e-3         # Table I, l_a
  lr_critic: 1.0e-3        # Table I, l_c
  gamma: 0.98              # Table I
  tau: 0.005               # Table I, interpolation factor mu of the target critics (Eq. 18)
  policy_noise: 0.2        # Table I, c: target policy smoothing (Eq. 15-16)
  noise_clip: 0.5          # clip of the smoothing noise (TD3's default; paper: not given)
  policy_delay: 2          # actor (and its target) updated every 2 critic steps (TD3; paper: not given)
  action_l2: 0.0           # weight of the original HER code's actor penalty action_l2 * mean((pi/a_max)^2) (HER code: 1;
                           # paper, Table I: none, so 0). Keeps a deterministic actor off the tanh bounds
                           # (rgcrl_trl/objectives/action_penalty.py); TD3-HER, RDDPG-HER, RGCRL, adversary; SAC-HER refuses != 0
  clip_target: false       # true: critic targets clamped to the sparse reward's return range [-1/(1-gamma), 0] (the HER code's
                           # clip_return; paper: none; rgcrl_trl/objectives/bounded_target.py). Needs the {-1, 0} goal reward
  on_nonfinite: raise      # a NaN/inf loss or gradient: "raise" (error naming it and the step) | "skip" (drop that step, count it)
model:
  hidden: [256, 256]       # hidden ReLU layer sizes of the actor and of each critic (Table I: 2 x 256; the HER code
                           # 3 x 256, rl-zoo 3 x 512)
eval:
  episodes: 10             # clean test episodes after every evaluated epoch
  final_episodes: 100      # test episodes of the final evaluation (paper: 100 per model)
  every_epochs: 1
  attacked: true           # also evaluate under the mixed attack of the `attack` section
attack:                    # the mixed attack (Eq. 3): every method is evaluated under it each epoch
                           # (eval_attacked/*); RGCRL also trains against it (loss side)
  delta_m: 0.0015          # L1 budget of ||Delta^m - 1||_1: TD3-HER's Reach robustness under this mixed attack is ~0.095,
                           # the paper's (calibration: docs/results.md, "The attack budget")
  delta_a: 0.0015          # L1 budget of ||Delta^a||_1, raw observation units (calibrated likewise)
  omega: 0.1               # Table I, probability of the black-box attack
  whitebox_steps: 1        # J (paper: not given): 1 vertex step from each of the 2 starts (strength and cost: docs/attacks.md)
  whitebox_restarts: 2     # independent random starts per state, the best kept (step_rule=frank_wolfe; paper: not given)
  step_rule: frank_wolfe   # white-box step: "frank_wolfe" (vertex of each ball along grad f, best iterate kept; docs/attacks.md) |
                           # "jacobian" (exact optimum of the linearised f over the vertices, from the policy's Jacobian) |
                           # "normalized" (Eq. 8's direction, rate step_size * budget / |grad|_1) | "paper" (literal Eq. 6-9 with eta, xi)
  whitebox_candidates: 1   # step_rule=jacobian: the K best linearised vertices checked with f (1: none checked)
  step_size: 0.25          # fraction of each budget per white-box step (step_rule=normalized)
  eta: 0.01                # Table I, white-box learning rate on Delta (Eq. 8; step_rule=paper)
  xi: 0.01                 # white-box dual learning rate (Eq. 9; step_rule=normalized|paper; paper: not given)
  blackbox_iterations: 10  # I of Algorithm 1 (paper: not given)
  blackbox_candidates: 16  # UCB candidates per iteration, random vertices of the budget (paper: not given; docs/attacks.md)
  ucb_beta: 2.0            # UCB exploration weight (paper: not given)
  blackbox_surrogate: closed_form  # black-box GP + UCB: "closed_form" (fast) | "botorch" (SingleTaskGP + UpperConfidenceBound, same picks, slower; docs/attacks.md)
logger:
  backend: wandb           # "wandb" | "csv" | "none"
  mode: offline            # "offline" (runs land in <out_dir>/<exp>/wandb, sync later) | "online"
  project: rgcrl-trl
  exp_name: null           # default: <method>_<task>_s<seed>
  out_dir: runs            # checkpoint.pt and summary.json go to <out_dir>/<exp_name>/
  progress_bar: true
  video: false             # final evaluation: render one test episode, clean and under the mixed attack, to
                           # <out_dir>/<exp_name>/final_video.gif and log it to wandb (rgcrl_trl.video)
checkpoint:
  every_epochs: 1          # write <out_dir>/<exp_name>/state.pt (everything needed to resume) every this many epochs
  keep_state: false        # keep state.pt (replay buffer included) after the run completes
resume: false              # continue the killed / stopped run in <out_dir>/<exp_name> from its state.pt
device: cpu                # where the learner (networks, losses, optimisers) and the replay buffer live: "cpu" | "cuda" |
                           # "cuda:<n>"; the simulator and the collector stay on the CPU (cuda: unmeasured, docs/benchmarks_overlap.md)
threads: 1                 # torch.set_num_threads (one per run: several runs share the cores, and more threads oversubscribe them)
