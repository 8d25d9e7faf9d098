"""The grasp-start curriculum of ``make_env(..., grasp_start=p)`` (PickAndPlace)."""
import numpy as np
import pytest
import torch

from rgcrl_trl.envs import is_grasp_start, make_env
from rgcrl_trl.config import ConfigError, load_config, validate

FINGER_WIDTH = 6   # observation index of the gripper opening (after ee position and velocity)
CUBE = 0.04


def test_share_of_grasp_starts_follows_the_seed_stream():
    draws = [is_grasp_start(s, 0.3) for s in range(4000)]
    assert abs(np.mean(draws) - 0.3) < 0.03
    assert draws == [is_grasp_start(s, 0.3) for s in range(4000)]   # a function of the seed
    assert not any(is_grasp_start(s, 0.0) for s in range(200))
    assert all(is_grasp_start(s, 1.0) for s in range(200))


def test_grasp_start_holds_the_cube_at_its_sampled_place_and_keeps_the_goal():
    plain, grasped = make_env("PickAndPlace", seed=7), make_env("PickAndPlace", seed=7, grasp_start=1.0)
    a, b = plain.reset(), grasped.reset()
    # same goal and object position as the normal reset with that seed
    torch.testing.assert_close(a["desired_goal"], b["desired_goal"])
    torch.testing.assert_close(b["achieved_goal"], a["achieved_goal"], atol=2e-3, rtol=0)
    # the end effector is at the cube and the fingers are closed on it (narrower than open)
    assert torch.linalg.vector_norm(b["observation"][:3] - b["achieved_goal"]) < 0.015
    assert 0.02 < float(b["observation"][FINGER_WIDTH]) < CUBE
    # moving up with the gripper closed carries the cube up; from the normal start it stays
    up = torch.tensor([0.0, 0.0, 1.0, -1.0])
    for env, td in ((plain, a), (grasped, b)):
        z0 = float(td["achieved_goal"][2])
        for _ in range(5):
            td = env.step(td.set("action", up))["next"]
        env_lift = float(td["achieved_goal"][2]) - z0
        if env is grasped:
            assert env_lift > 0.1
        else:
            assert abs(env_lift) < 1e-3
    plain.close(), grasped.close()


def test_grasp_start_episodes_repeat_exactly():
    def run():
        env = make_env("PickAndPlace", seed=3, grasp_start=0.5)
        obs = [env.reset()["observation"].clone() for _ in range(6)]
        env.close()
        return torch.stack(obs)
    first = run()
    torch.testing.assert_close(first, run(), atol=0, rtol=0)
    widths = first[:, FINGER_WIDTH]
    assert (widths > 0.02).any() and (widths < 1e-3).any()   # both kinds of start occur


@pytest.mark.parametrize("share", [-0.1, 1.5, "half"])
def test_bad_grasp_share_is_named(share):
    with pytest.raises(ValueError, match="grasp_start"):
        make_env("PickAndPlace", grasp_start=share)


def test_grasp_start_refused_without_a_free_gripper():
    with pytest.raises(ValueError, match="PandaPush-v3"):
        make_env("Push", grasp_start=0.5)


def test_config_validates_grasp_start_and_trains_with_it_only():
    from rgcrl_trl.pipeline import make_envs
    with pytest.raises(ConfigError, match="env.grasp_start"):
        validate(load_config("recipes/config_td3_her.yaml", ["env.grasp_start=2.0"]))
    cfg = validate(load_config("recipes/config_td3_her.yaml",
                               ["env.task=PickAndPlace", "env.grasp_start=1.0"]))
    from rgcrl_trl.pipeline import train_env_kwargs   # the overlapped worker's train env too
    assert train_env_kwargs(cfg)["grasp_start"] == 1.0
    env, eval_env = make_envs(cfg)
    assert float(env.reset()["observation"][FINGER_WIDTH]) > 0.02      # training env: grasped
    assert float(eval_env.reset()["observation"][FINGER_WIDTH]) < 1e-3  # test env: normal reset
    env.close(), eval_env.close()
