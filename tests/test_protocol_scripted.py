"""Table II's test protocol on a scripted env whose every outcome is known in advance.

Success of an episode is ``is_success`` at its *last* step; robustness is Eq. 4 averaged over
the steps of each episode, then over the episodes; Table II pools seeds x episodes. The
episodes below are built so that the other readings (success at any step, f pooled over all
steps, the f of the step after the last, an unweighted mean of seed means) give other
numbers.
"""
import math

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, exploration_type

from rgcrl_trl import sweep
from rgcrl_trl.attacks.base import Attack
from rgcrl_trl.rollouts import evaluate_policy, evaluate_under_attack
from rgcrl_trl.sweep import EvalSettings, Run
from test_sweep import fake_eval

# Each episode: the observations s_0 .. s_T (the first two coordinates carry the norm that the
# attack below turns into f) and the success flag after each of its T steps. The scripted
# policy acts a = s[:2] and the attack shows 2 s, so f_t = ||s_t[:2]||_2 at every step t.
EPISODES = [
    # [F, T, F]: reaches the goal and leaves it: a failure. f = 5, 1, 10 -> mean 16 / 3
    {"obs": [(3, 4), (0, 1), (6, 8), (60, 80)], "success": [False, True, False]},
    # [F, F, T]: a success. f = 1, 2, 3 -> mean 2
    {"obs": [(1, 0), (0, 2), (3, 0), (100, 0)], "success": [False, False, True]},
    # [F, T], two steps (it terminates): a success. f = 2, 4 -> mean 3
    {"obs": [(0, 2), (4, 0), (0, 50)], "success": [False, True]},
]
F_MEANS = [16 / 3, 2.0, 3.0]
SUCCESS = [0.0, 1.0, 1.0]


class ScriptedEnv(EnvBase):
    """Plays ``EPISODES`` in order, one per reset; the action is ignored. Reward 0 on a
    success step, else -1; the episode ends (terminated) after its last scripted step."""

    def __init__(self, episodes=EPISODES):
        super().__init__(batch_size=())
        self.episodes, self.e, self.t = episodes, -1, 0
        self.actions = []          # every action the env was given, in order
        self.observation_spec = Composite(
            observation=Unbounded(shape=(2,)), desired_goal=Unbounded(shape=(1,)),
            is_success=Categorical(2, shape=(1,), dtype=torch.bool))
        self.action_spec = Bounded(-1e3, 1e3, shape=(2,))
        self.reward_spec = Unbounded(shape=(1,))

    def _obs(self, success):
        ep = self.episodes[self.e]
        return {"observation": torch.tensor(ep["obs"][self.t], dtype=torch.float32),
                "desired_goal": torch.zeros(1),
                "is_success": torch.tensor([success])}

    def _reset(self, tensordict=None):
        self.e, self.t = (self.e + 1) % len(self.episodes), 0
        return TensorDict(self._obs(False), [])

    def _step(self, tensordict):
        self.actions.append(tensordict["action"].tolist())
        success = self.episodes[self.e]["success"][self.t]
        self.t += 1
        last = self.t == len(self.episodes[self.e]["success"])
        return TensorDict({**self._obs(success), "reward": torch.tensor([0.0 if success else -1.0]),
                           "done": torch.tensor([last]), "terminated": torch.tensor([last])}, [])

    def _set_seed(self, seed):
        return seed


def _act(s, g):
    """a = s[:2] when deterministic; +100 otherwise (so a random-mode evaluation shows)."""
    noise = 0.0 if exploration_type() == ExplorationType.DETERMINISTIC else 100.0
    return s[..., :2] * 1.0 + noise


def policy():
    return TensorDictModule(_act, in_keys=["observation", "desired_goal"], out_keys=["action"])


class Doubling(Attack):
    """Shows the policy s~ = 2 s (no budget: the protocol, not an attack, is under test)."""

    def _attack(self, flat, clean_action, dims):
        return {k: 2 * v for k, v in self._obs(flat).items()}


def test_success_is_the_flag_at_the_last_step():
    out = evaluate_policy(ScriptedEnv(), policy(), 3, 10, per_episode=True)
    assert out["successes"] == SUCCESS                  # [F,T,F] -> 0, [F,F,T] -> 1, [F,T] -> 1
    assert out["success_rate"] == pytest.approx(2 / 3)
    assert out["return"] == pytest.approx((-2 - 2 - 1) / 3)
    assert out["episodes"] == 3


def test_robustness_is_f_averaged_over_each_episodes_steps_then_over_episodes():
    out = evaluate_under_attack(ScriptedEnv(), policy(), Doubling(policy()), 3, 10,
                                per_episode=True)
    assert out["successes"] == SUCCESS
    assert out["robustness_per_episode"] == pytest.approx(F_MEANS)
    assert out["robustness"] == pytest.approx(sum(F_MEANS) / 3)            # 31 / 9
    assert out["robustness"] != pytest.approx((16 + 6 + 6) / 8)            # not all steps pooled
    mean = sum(F_MEANS) / 3
    assert out["robustness_std"] == pytest.approx(
        math.sqrt(sum((f - mean) ** 2 for f in F_MEANS) / 3))
    assert out["success_rate"] == pytest.approx(2 / 3)
    assert out["success_std"] == pytest.approx(math.sqrt(2 / 3 * 1 / 3))
    short = evaluate_under_attack(ScriptedEnv(), policy(), Doubling(policy()), 1, 10)
    assert set(short) == {"success_rate", "success_std", "robustness", "robustness_std"}


def test_the_deterministic_policy_acts_on_what_it_observes():
    """Clean: a_t = s_t[:2]; under attack (Fig. 4): a_t = pi(s~_t) = 2 s_t[:2]."""
    env = ScriptedEnv(EPISODES[:1])
    evaluate_policy(env, policy(), 1, 10)
    assert env.actions == [[3.0, 4.0], [0.0, 1.0], [6.0, 8.0]]
    env = ScriptedEnv(EPISODES[:1])
    evaluate_under_attack(env, policy(), Doubling(policy()), 1, 10)
    assert env.actions == [[6.0, 8.0], [0.0, 2.0], [12.0, 16.0]]


def test_episode_length_defaults_and_argument_checks():
    """Without max_steps: the env's max_episode_steps, else 50 (evaluate_policy); 50
    (evaluate_under_attack). The per-episode lists are opt-in; episodes must be >= 1."""
    # 60 steps, at the goal after step 50 only
    long = [{"obs": [(1, 0)] * 61, "success": [False] * 49 + [True] + [False] * 10}]
    env = ScriptedEnv(long)
    assert evaluate_policy(env, policy(), 1)["success_rate"] == 1.0 and len(env.actions) == 50
    env = ScriptedEnv(long)
    env.max_episode_steps = 60
    out = evaluate_policy(env, policy(), 1)
    assert out["success_rate"] == 0.0 and len(env.actions) == 60 and "successes" not in out
    env = ScriptedEnv(long)
    out = evaluate_under_attack(env, policy(), Doubling(policy()), 1)
    assert len(env.actions) == 50 and out["success_rate"] == 1.0
    assert "successes" not in out and "robustness_per_episode" not in out
    assert evaluate_policy(ScriptedEnv(), policy(), 1, 10)["episodes"] == 1
    for bad in (0, -1, 2.0):
        with pytest.raises(ValueError, match="episodes must be a positive int"):
            evaluate_policy(ScriptedEnv(), policy(), bad, 10)
        with pytest.raises(ValueError, match="episodes must be a positive int"):
            evaluate_under_attack(ScriptedEnv(), policy(), Doubling(policy()), bad, 10)


def test_an_episode_cut_at_max_steps_is_judged_at_its_cut():
    """max_steps = 2: episode [F, T, F] ends after [F, T], a success, with f = (5 + 1) / 2."""
    out = evaluate_under_attack(ScriptedEnv(), policy(), Doubling(policy()), 1, 2,
                                per_episode=True)
    assert out["successes"] == [1.0] and out["robustness_per_episode"] == pytest.approx([3.0])


def test_seeds_times_episodes_pooling_of_the_scripted_results(tmp_path):
    """Two "seeds": the first plays the three episodes, the second the last two. Table II's
    row pools the five episodes; each seed's own mean is beside it."""
    settings = EvalSettings(budget_scales=(1.0,))
    runs = [Run("rgcrl", "Reach", s, tmp_path) for s in (0, 1)]
    for run, episodes in zip(runs, (EPISODES, EPISODES[1:])):
        out = evaluate_under_attack(ScriptedEnv(episodes), policy(), Doubling(policy()),
                                    len(episodes), 10, per_episode=True)
        fake_eval(run, settings, out["successes"], out["robustness_per_episode"])
    (row,) = sweep.table2_rows(sweep.collect(runs))
    successes, f = SUCCESS + SUCCESS[1:], F_MEANS + F_MEANS[1:]
    mean_s, mean_f = sum(successes) / 5, sum(f) / 5                       # 0.8, (31/3 + 5) / 5
    assert row["episodes"] == 5 and row["seeds"] == 2
    assert row["success"] == pytest.approx(mean_s)
    assert row["success_std"] == pytest.approx(math.sqrt(mean_s * (1 - mean_s)))
    assert row["robustness"] == pytest.approx(mean_f)
    assert row["robustness_std"] == pytest.approx(
        math.sqrt(sum((x - mean_f) ** 2 for x in f) / 5))
    # not the mean of the two seed means (2/3 and 1; 31/9 and 2.5)
    assert row["success"] != pytest.approx((2 / 3 + 1) / 2)
    assert row["success_by_seed"] == "0.6667 1"
    assert row["robustness_by_seed"] == f"{31 / 9:.4g} 2.5"
    assert row["robustness_seed_std"] == pytest.approx(abs(31 / 9 - 2.5) / 2)
