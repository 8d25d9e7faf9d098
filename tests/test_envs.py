import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from rgcrl_trl.envs import GoalReward, goal_reward_fn, make_env, panda_task


@pytest.fixture(scope="module")
def reach():
    return make_env("Reach", seed=0)


@pytest.mark.parametrize("task", ["Reach", "Push", "PandaPickAndPlace-v3"])
def test_specs_and_keys(task):
    env = make_env(task, seed=1)
    check_env_specs(env)
    td = env.rollout(3)
    for key in ["observation", "achieved_goal", "desired_goal", "action",
                ("next", "reward"), ("next", "done"), ("next", "terminated"),
                ("next", "truncated"), ("next", "is_success")]:
        assert key in td.keys(True), key
    assert td["next", "is_success"].dtype == torch.bool


def test_dims_match_paper():
    # paper Sec. IV-A: state+goal 9 / 21 / 22 dims; actions 3 / 3 / 4.
    for task, (state_goal, act) in {"Reach": (9, 3), "Push": (21, 3), "PickAndPlace": (22, 4)}.items():
        env = make_env(task)
        spec = env.observation_spec
        assert spec["observation"].shape[-1] + spec["desired_goal"].shape[-1] == state_goal
        assert env.full_action_spec["action"].shape[-1] == act


def _go_to_goal(td):
    # proportional controller on the end-effector position: reaches the goal within 50 steps
    err = td["desired_goal"] - td["observation"][..., :3]
    td["action"] = (10 * err).clamp(-1, 1)
    return td


@pytest.mark.parametrize("terminate", [False, True])
def test_fixed_length_episodes_despite_success(terminate):
    env = make_env("Reach", seed=3, terminate_on_success=terminate)
    td = env.rollout(60, _go_to_goal, break_when_any_done=True)
    succ = td["next", "is_success"].squeeze(-1)
    assert succ.any(), "the scripted controller should reach the goal"
    if terminate:  # panda-gym's own behaviour: the episode ends at the first success
        assert len(td) == int(succ.nonzero()[0]) + 1
        assert td["next", "terminated"][-1].item()
    else:  # default: exactly 50 steps, ended by truncation only, success keeps being reported
        assert len(td) == 50
        assert not td["next", "terminated"].any()
        assert td["next", "truncated"].squeeze(-1).nonzero().flatten().tolist() == [49]
        assert succ[-1]


def test_unknown_task_lists_valid_ones():
    with pytest.raises(ValueError, match="PickAndPlace.*PandaReach-v3"):
        make_env("Reech")


@pytest.mark.parametrize("reward_type", ["sparse", "dense"])
def test_reward_fn_equals_panda_compute_reward(reward_type):
    env = make_env("Push", reward_type=reward_type)
    fn, task = goal_reward_fn(env), panda_task(env)
    assert fn.reward_type == reward_type
    g = torch.Generator().manual_seed(0)
    desired = torch.rand(500, 3, generator=g) * 0.3
    # half the points within ~threshold of the goal, so both reward values occur
    offset = torch.randn(500, 3, generator=g)
    offset = offset / offset.norm(dim=-1, keepdim=True) * torch.rand(500, 1, generator=g) * 0.1
    achieved = desired + offset
    ours = fn(achieved, desired).squeeze(-1).numpy()
    theirs = task.compute_reward(achieved.numpy(), desired.numpy(), {})
    np.testing.assert_allclose(ours, theirs, rtol=1e-6, atol=1e-7)
    np.testing.assert_array_equal(fn.is_success(achieved, desired).squeeze(-1).numpy(),
                                  task.is_success(achieved.numpy(), desired.numpy()))
    if reward_type == "sparse":
        assert 0 < (ours == 0).mean() < 1


def test_env_reward_is_goal_reward_of_next_achieved_goal(reach):
    td = reach.rollout(50, _go_to_goal)
    r = GoalReward(0.05)(td["next", "achieved_goal"], td["next", "desired_goal"])
    torch.testing.assert_close(r, td["next", "reward"])


def test_seeded_envs_repeat():
    a = make_env("Push", seed=7).reset()
    b = make_env("Push", seed=7).reset()
    torch.testing.assert_close(a["desired_goal"], b["desired_goal"])
    torch.testing.assert_close(a["observation"], b["observation"])


def test_bad_arguments():
    with pytest.raises(ValueError, match="max_episode_steps"):
        make_env("Reach", max_episode_steps=0)
    with pytest.raises(ValueError, match="reward_type"):
        GoalReward(0.05, "shaped")
    with pytest.raises(ValueError, match="Flip"):
        make_env("PandaFlip-v3")
