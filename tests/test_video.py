"""Videos of test episodes (rgcrl_trl.video, ``evaluate --video``): frames, files, errors."""
from __future__ import annotations

import sys

import numpy as np
import pytest
import torch
from PIL import Image

from rgcrl_trl.attacks import make_attack
from rgcrl_trl.envs import make_env
from rgcrl_trl.models import make_actor_critic
from rgcrl_trl.video import compose, record_video, render_episodes, write_video

torch.set_num_threads(1)
W, H = 32, 24


@pytest.fixture(scope="module")
def actor():
    torch.manual_seed(0)
    env = make_env("Reach", seed=0, max_episode_steps=2)
    actor, _, _ = make_actor_critic(env)
    env.close()
    return actor


def test_two_step_episode_renders_clean_and_attacked_from_the_same_start(actor, tmp_path):
    clean = render_episodes("Reach", actor, steps=2, seed=3, width=W, height=H, every=1,
                            label="clean")
    attack = make_attack("mixed", actor, seed=4, delta_m=0.05, delta_a=0.05)
    attacked = render_episodes("Reach", actor, attack=attack, steps=2, seed=3, width=W,
                               height=H, every=1, label="mixed")
    for panel in (clean, attacked):
        (frames,) = panel.episodes
        assert frames.shape == (3, H, W, 3) and frames.dtype == np.uint8   # reset + 2 steps
        assert panel.steps == [[0, 1, 2]]
        assert frames.std() > 10                                   # a scene, not a blank
    assert np.array_equal(clean.episodes[0][0], attacked.episodes[0][0])   # same start
    assert clean.robustness == [0.0] and attacked.robustness[0] > 0          # Eq. 4 > 0

    video = compose([clean, attacked], hold=2)
    assert video.shape == (3 + 2, H + 14, 2 * W, 3)
    assert np.array_equal(video[0, 14:, :W], clean.episodes[0][0])          # under the band
    assert np.array_equal(video[0, 14:, W:], attacked.episodes[0][0])
    assert np.array_equal(video[-1], video[-2])                             # held last frame

    path = write_video(video, tmp_path / "ep.gif", fps=10)
    with Image.open(path) as gif:
        assert gif.size == (2 * W, H + 14)
        # identical frames (the held ones) are merged into one longer frame
        assert 2 <= gif.n_frames <= len(video)
        first = np.asarray(gif.convert("RGB"), dtype=float)
    assert np.abs(first - video[0]).mean() < 12                   # 64 colours: close to it


def test_every_keeps_the_reset_every_nth_step_and_the_last(actor):
    panel = render_episodes("Reach", actor, steps=3, seed=0, width=W, height=H, every=2,
                            episodes=2)
    assert [len(f) for f in panel.episodes] == [3, 3] and panel.steps == [[0, 2, 3]] * 2


def test_record_video_from_a_released_policy(tmp_path):
    out = record_video("models/Reach/rgcrl_s0.pt", tmp_path / "v.gif", attack="mixed",
                       steps=2, width=W, height=H, every=1)
    assert [p["label"] for p in out["panels"]] == ["RGCRL, clean", "RGCRL, mixed attack"]
    assert out["shape"] == [H + 14, 2 * W, 3] and out["frames"] == 3 + 4
    with Image.open(tmp_path / "v.gif") as gif:
        assert gif.size == (2 * W, H + 14)


def test_bad_video_input_errors_name_the_value(actor, tmp_path, monkeypatch):
    frames = np.zeros((2, H, W, 3), np.uint8)
    with pytest.raises(ValueError, match=r"'\.avi'"):
        write_video(frames, tmp_path / "x.avi")
    with pytest.raises(ValueError, match="does not exist"):
        write_video(frames, tmp_path / "missing" / "x.gif")
    with pytest.raises(ValueError, match="float64"):
        write_video(frames.astype(float), tmp_path / "x.gif")
    with pytest.raises(ValueError, match="'bogus'"):
        record_video("models/Reach/rgcrl_s0.pt", tmp_path / "x.gif", attack="bogus")
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        record_video(tmp_path / "nope.pt", tmp_path / "x.gif")
    monkeypatch.setitem(sys.modules, "imageio", None)             # the video extra missing
    with pytest.raises(ImportError, match=r"rgcrl-trl\[video\]"):
        write_video(frames, tmp_path / "x.mp4")


def test_mp4_is_written_and_readable(tmp_path):
    iio = pytest.importorskip("imageio.v2")
    pytest.importorskip("imageio_ffmpeg")
    frames = np.random.default_rng(0).integers(0, 255, (5, H, W, 3), dtype=np.uint8)
    write_video(frames, tmp_path / "x.mp4", fps=5)
    back = iio.mimread(tmp_path / "x.mp4")
    assert len(back) == 5 and back[0].shape == (H, W, 3)


def test_evaluate_cli_video_errors(capsys):
    from rgcrl_trl.evaluate import main
    for args, msg in ((["--video", "x.avi"], "'.avi'"),
                      (["--video", "x.gif", "--attack", "bogus"], "'bogus'")):
        with pytest.raises(SystemExit) as exit_:
            main(["models/Reach/rgcrl_s0.pt", *args])
        assert exit_.value.code == 2 and msg in capsys.readouterr().err


def test_final_video_of_a_run_config(actor, tmp_path):
    """``logger.video=true``'s video: one episode, clean and under the run's mixed attack."""
    from omegaconf import OmegaConf

    from rgcrl_trl.config import load_config
    from rgcrl_trl.video import final_video
    cfg = load_config("recipes/config_rgcrl.yaml", ["env.episode_steps=2"])
    out = final_video(cfg, actor, None, tmp_path, seed=1)
    assert out["logged"] is False and (tmp_path / "final_video.gif").is_file()
    assert [p["label"] for p in out["panels"]] == ["RGCRL, clean", "RGCRL, mixed attack"]
    assert OmegaConf.select(cfg, "logger.video") is False          # off by default


def test_runs_saved_before_the_video_and_surrogate_fields_still_resume():
    from rgcrl_trl.resume import config_differences
    saved = {"logger": {"backend": "wandb"}, "attack": {"ucb_beta": 2.0}}
    now = {"logger": {"backend": "wandb", "video": True},
           "attack": {"ucb_beta": 2.0, "blackbox_surrogate": "closed_form"}}
    assert config_differences(saved, now) == []
    now["attack"]["blackbox_surrogate"] = "botorch"                  # a different attack
    assert config_differences(saved, now) == ["attack.blackbox_surrogate: None -> 'botorch'"]


@pytest.mark.slow
def test_recipe_logs_its_final_video_to_wandb(tmp_path):
    from test_recipes import TINY, load_recipe
    load_recipe("td3_her").main([*TINY, "env.episode_steps=6", f"logger.out_dir={tmp_path}",
                                 "logger.backend=wandb", "logger.exp_name=run",
                                 "logger.video=true"])
    run = tmp_path / "run"
    with Image.open(run / "final_video.gif") as gif:
        assert gif.size == (2 * 240, 160 + 14)
    logged = list((run / "wandb").glob("offline-run-*/files/media/videos/final/*.gif"))
    assert len(logged) == 1, "the video is not in the offline wandb run"
