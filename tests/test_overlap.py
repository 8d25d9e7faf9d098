"""Collection in a worker process (``collector.overlap=true``): the one-episode lag, same seed
same run, exact resume after a SIGKILL."""
import copy
import functools
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from rgcrl_trl.run_files import load_checkpoint
from rgcrl_trl.collection import OverlappedCollector
from rgcrl_trl.config import ConfigError
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from test_recipes import TINY, load_recipe  # noqa: E402

OVERLAP = [*TINY, "collector.overlap=true", "logger.backend=none", "logger.exp_name=run"]


@pytest.mark.slow
def test_episode_k_plus_1_is_collected_with_the_policy_as_episode_k_arrived():
    """The actor's weights and the normaliser's statistics both lag by one episode, and
    never change inside one: each episode's actions are the deterministic actor's, under the
    snapshot taken when the previous episode reached the learner."""
    torch.manual_seed(0)
    env = make_env("Reach", seed=0)
    actor, _, normalizer = make_actor_critic(env)
    collector = OverlappedCollector(functools.partial(make_env, "Reach", seed=0), actor,
                                    frames_per_batch=50, total_frames=250, seed=0,
                                    sync={"normalizer": normalizer})
    # snapshots[k]: the policy episode k must have been collected with (episode 0: the
    # initial one; episode k + 1: the learner's as episode k arrives, before it learns on it)
    episodes, snapshots = [], [copy.deepcopy((actor, normalizer))]
    for episode in collector:
        episodes.append(episode)
        snapshots.append(copy.deepcopy((actor, normalizer)))
        with torch.no_grad():   # "learning on episode k": weights and statistics move
            for p in actor.parameters():
                p.add_(0.05 * torch.randn_like(p))
        normalizer.update(episode)
    collector.shutdown()
    assert not collector._proc.is_alive()
    assert len(episodes) == 5

    def actions(snapshot, episode):
        net, _ = copy.deepcopy(snapshot)   # the copy's actor reads the copy's normaliser
        with torch.no_grad():
            return torch.stack([net(td.clone())["action"] for td in episode.exclude("next")])

    for j, episode in enumerate(episodes):
        assert torch.allclose(actions(snapshots[j], episode), episode["action"], atol=1e-6), j
        if j >= 1:   # the test can tell: the policy of one episode later (no lag) differs
            assert not torch.allclose(actions(snapshots[j + 1], episode), episode["action"],
                                      atol=1e-4), j


def test_a_policy_whose_normaliser_is_not_synced_is_refused():
    env = make_env("Reach", seed=0)
    actor, _, _ = make_actor_critic(env)
    with pytest.raises(ValueError, match="normaliser that is not in sync"):
        OverlappedCollector(functools.partial(make_env, "Reach", seed=0), actor,
                            frames_per_batch=50)


def test_overlap_refuses_a_train_env_the_worker_cannot_build():
    from torchrl.envs import StepCounter, TransformedEnv

    from rgcrl_trl.config import load_config
    from rgcrl_trl.pipeline import make_collector

    cfg = load_config(ROOT / "recipes" / "config_td3_her.yaml", ["collector.overlap=true"])
    env = TransformedEnv(make_env("Reach", seed=0), StepCounter())
    with pytest.raises(ConfigError, match="collector.overlap=true.*TransformedEnv"):
        make_collector(cfg, env, None)


@pytest.mark.slow
def test_overlapped_runs_with_one_seed_are_identical(tmp_path):
    recipe = load_recipe("td3_her")
    weights = []
    for name in ("a", "b"):
        recipe.main([*OVERLAP, f"logger.out_dir={tmp_path / name}"])
        weights.append(load_checkpoint(tmp_path / name / "run" / "checkpoint.pt")["loss"])
    for key in weights[0]:
        assert torch.equal(weights[0][key], weights[1][key]), key


@pytest.mark.slow
def test_an_overlapped_run_killed_and_resumed_ends_with_the_uninterrupted_weights(tmp_path):
    """RGCRL Reach, 300 env steps, overlapped: SIGKILL after the first state.pt (the worker
    ends with its pipe), resume: the same weights, dual variable and counters as a run that
    was never stopped."""
    from test_reliability import _wait_for_new_state

    args = [*OVERLAP, "collector.epochs=3"]
    load_recipe("rgcrl").main([*args, f"logger.out_dir={tmp_path / 'ref'}"])
    env = {k: v for k, v in os.environ.items() if k != "WANDB_SERVICE"}
    cmd = [sys.executable, str(ROOT / "recipes" / "rgcrl.py"), *args,
           f"logger.out_dir={tmp_path / 'cut'}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)
    _wait_for_new_state(tmp_path / "cut" / "run" / "state.pt", proc=proc)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    state = load_checkpoint(tmp_path / "cut" / "run" / "state.pt", kind="state")
    assert state["trainer"]["collector"]["episode"] is not None   # the episode in flight, saved
    done = subprocess.run([*cmd, "resume=true"], cwd=ROOT, capture_output=True, text=True,
                          env=env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "[resume]" in done.stdout
    ref = load_checkpoint(tmp_path / "ref" / "run" / "checkpoint.pt")
    got = load_checkpoint(tmp_path / "cut" / "run" / "checkpoint.pt")
    assert got["counters"] == ref["counters"] == {"collected_frames": 300, "optim_steps": 18}
    for key in ref["loss"]:
        assert torch.equal(got["loss"][key], ref["loss"][key]), key
    for key in ref["normalizer"]:
        assert torch.equal(got["normalizer"][key], ref["normalizer"][key]), key


@pytest.mark.slow
def test_device_cpu_given_explicitly_trains_as_the_default(tmp_path):
    """``device=cpu``: the learner, its optimisers and the replay buffer on the device named,
    the same run as the default (the device path on a machine without a GPU)."""
    recipe = load_recipe("rgcrl")
    weights = []
    for name, extra in (("default", []), ("cpu", ["device=cpu"])):
        run = recipe.main([*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}",
                           f"logger.exp_name={name}", *extra])
        assert run.completed
        weights.append(load_checkpoint(tmp_path / name / "checkpoint.pt")["loss"])
    for key in weights[0]:
        assert torch.equal(weights[0][key], weights[1][key]), key
        assert weights[1][key].device.type == "cpu"


@pytest.mark.parametrize("device, message", [
    ("tpu", "device='tpu' is invalid"),
    ("cuda:x", "device='cuda:x' is invalid"),
])
def test_a_bad_device_is_named(device, message, tmp_path):
    with pytest.raises(ConfigError, match=message):
        load_recipe("td3_her").main([*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}",
                                     f"device={device}"])


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has a CUDA device")
def test_device_cuda_without_a_gpu_says_so(tmp_path):
    with pytest.raises(ConfigError, match="sees no CUDA device; use device=cpu"):
        load_recipe("rgcrl").main([*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}",
                                   "device=cuda"])
