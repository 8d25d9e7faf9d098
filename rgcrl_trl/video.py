"""Videos of test episodes (paper, Fig. 4's testing scheme), clean and attacked, side by side.

    python -m rgcrl_trl.video models/Push/rgcrl_s0.pt models/Push/td3_her_s0.pt \
        --attack mixed --no-clean --out push.gif
    python -m rgcrl_trl.evaluate models/Push/rgcrl_s0.pt --video push.mp4 --attack mixed

Every panel is one policy in one condition (clean, or observing ``s~`` of an attack of the
zoo at every step), rendered offscreen by pybullet's CPU renderer (panda-gym's default
``render_mode="rgb_array", renderer="Tiny"``: no display needed). All panels replay the same
test episodes (a fresh env seeded with ``seed`` per panel, the attack seeded ``seed + 1``, as
:func:`rgcrl_trl.protocol.evaluate_checkpoint` does), so the clean and the attacked robot start
from the same state towards the same goal. Episodes follow one another; a caption band over
each panel names it and shows the step, then the episode's success and robustness (Eq. 4).

``.gif`` is written with pillow; ``.mp4`` needs imageio and imageio-ffmpeg
(``pip install rgcrl-trl[video]``).

What it does not do: it renders only the kept frames (``every``), so it is no faster to ask
for a long video and subsample it later; it does not render the goal of an attack (the goal is
never attacked).
"""
from __future__ import annotations

import argparse
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from rgcrl_trl.attacks import ObservationAttack
from rgcrl_trl.envs import make_env, panda_task
from rgcrl_trl.export import recipe_method
from rgcrl_trl.rollouts import DIVERGENCE_KEY
from rgcrl_trl.sweep.pool import LABELS

__all__ = ["CAMERA", "FORMATS", "Panel", "check_video_path", "compose", "final_video",
           "log_video_file", "method_label", "record_policies", "record_video",
           "render_episodes", "write_video"]

#: camera of every frame (panda-gym ``PyBullet.render`` arguments): the table, robot and goal
CAMERA = {"target_position": (-0.15, 0.0, 0.12), "distance": 1.0, "yaw": 45.0, "pitch": -25.0}
#: file suffixes :func:`write_video` writes
FORMATS = (".gif", ".mp4")
#: panda-gym's control step (20 substeps of 1/500 s): frames per second in real time
REAL_TIME_FPS = 25.0
_CAPTION_PX = 14


@dataclass
class Panel:
    """One panel: its caption and, per episode, frames ``(T_e, H, W, 3)`` uint8, the env step
    of each frame, success and robustness (mean Eq. 4 over the steps; 0 for a clean episode)."""
    label: str
    steps: list[list[int]] = field(default_factory=list)
    episodes: list[np.ndarray] = field(default_factory=list)
    successes: list[bool] = field(default_factory=list)
    robustness: list[float] = field(default_factory=list)


def _check_size(width: int, height: int, every: int) -> None:
    for name, v in (("width", width), ("height", height), ("every", every)):
        if not (isinstance(v, int) and not isinstance(v, bool) and v > 0):
            raise ValueError(f"{name} must be a positive int, got {v!r}")


@torch.no_grad()
def render_episodes(task: str, policy, *, attack=None, episodes: int = 1, steps: int = 50,
                    seed: int = 0, width: int = 240, height: int = 160, every: int = 2,
                    label: str = "") -> Panel:
    """Roll out ``episodes`` deterministic test episodes of ``policy`` on a fresh ``task`` env
    seeded ``seed`` (under ``attack`` if given: Fig. 4) and render the state after the reset
    and after every ``every``-th step, and after the last step: ``steps // every + 1`` frames
    (``+ 1`` when ``every`` does not divide ``steps``) of ``(height, width, 3)`` per episode."""
    if not (isinstance(episodes, int) and episodes > 0):
        raise ValueError(f"episodes must be a positive int, got {episodes!r}")
    _check_size(width, height, every)
    env = make_env(task, seed=seed, max_episode_steps=steps)
    if attack is not None:
        env = TransformedEnv(env, ObservationAttack(attack, divergence_key=DIVERGENCE_KEY))
    sim = panda_task(env).sim
    camera = {**CAMERA, "target_position": np.asarray(CAMERA["target_position"])}

    def frame():
        return sim.render(width=width, height=height, **camera)

    panel = Panel(label)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(episodes):
            frames, at, t = [], [0], [0]

            def keep(env_, td):
                t[0] += 1                 # called after every step but the last
                if t[0] % every == 0:
                    frames.append(frame())
                    at.append(t[0])

            td = env.reset()
            frames.append(frame())
            out = env.rollout(steps, policy, tensordict=td, auto_reset=False,
                              break_when_any_done=True, callback=keep)
            if at[-1] != out.shape[0]:    # the state after the last step
                frames.append(frame())
                at.append(out.shape[0])
            panel.episodes.append(np.stack(frames))
            panel.steps.append(at)
            panel.successes.append(bool(out["next", "is_success"][-1].item()))
            panel.robustness.append(float(out[DIVERGENCE_KEY].mean())
                                    if attack is not None else 0.0)
    env.close()
    return panel


def _caption(img: np.ndarray, left: str, right: str) -> np.ndarray:
    """``img`` under a dark band holding ``left`` and ``right`` (pillow's default font)."""
    from PIL import Image, ImageDraw

    band = Image.new("RGB", (img.shape[1], _CAPTION_PX), (40, 40, 40))
    draw = ImageDraw.Draw(band)
    draw.text((3, 1), left, fill=(255, 255, 255))
    w = draw.textlength(right)
    draw.text((img.shape[1] - w - 3, 1), right, fill=(255, 255, 255))
    return np.concatenate([np.asarray(band), img], 0)


def compose(panels: list[Panel], *, hold: int = 4, captions: bool = True) -> np.ndarray:
    """The panels side by side, episode after episode: ``(T, H [+ caption], sum W, 3)``.

    A panel whose episode is shorter repeats its last frame; each episode's last frame is held
    ``hold`` more frames, captioned with its success and robustness."""
    if not panels:
        raise ValueError("no panel to compose")
    n_ep = {len(p.episodes) for p in panels}
    if len(n_ep) != 1:
        raise ValueError(f"panels hold different numbers of episodes: {sorted(n_ep)}")
    video = []
    for e in range(n_ep.pop()):
        length = max(len(p.episodes[e]) for p in panels)
        for t in range(length + hold):
            row = []
            for p in panels:
                frames = p.episodes[e]
                img = frames[min(t, len(frames) - 1)]
                if captions:
                    if t < len(frames) - 1:
                        right = f"ep {e + 1}  step {p.steps[e][t]}"
                    else:
                        right = ("success" if p.successes[e] else "fail") + (
                            f"  f {p.robustness[e]:.3f}" if p.robustness[e] else "")
                    img = _caption(img, p.label, right)
                row.append(img)
            video.append(np.concatenate(row, 1))
    return np.stack(video)


def write_video(frames: np.ndarray, path: str | Path, fps: float = REAL_TIME_FPS / 2) -> Path:
    """Write ``frames`` ``(T, H, W, 3)`` uint8 to ``path``: ``.gif`` (pillow, one shared
    64-colour palette, no dithering: small files) or ``.mp4`` (imageio + imageio-ffmpeg)."""
    path = check_video_path(path)
    suffix = path.suffix.lower()
    frames = np.asarray(frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(f"frames must be a non-empty (T, H, W, 3) uint8 array, got "
                         f"{frames.dtype} {frames.shape}")
    if not (fps > 0):
        raise ValueError(f"fps must be > 0, got {fps!r}")
    if suffix == ".mp4":
        try:
            import imageio.v2 as imageio
            import imageio_ffmpeg  # noqa: F401
        except ImportError:
            raise ImportError(f"writing {str(path)!r} needs imageio and imageio-ffmpeg: "
                              f"pip install 'rgcrl-trl[video]' (or write a .gif)") from None
        # macro_block_size 1: any frame size (the codec pads none)
        imageio.mimwrite(path, list(frames), fps=fps, macro_block_size=1)
        return path
    from PIL import Image

    first = Image.fromarray(frames[len(frames) // 2])
    palette = first.quantize(colors=64, method=Image.Quantize.MEDIANCUT)
    images = [Image.fromarray(f).quantize(palette=palette, dither=Image.Dither.NONE)
              for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], loop=0, optimize=True,
                   duration=max(int(round(1000 / fps)), 20))
    return path


def check_video_path(path: str | Path) -> Path:
    """``path`` as a Path if it names a ``.gif`` / ``.mp4`` file that can be written (its
    directory exists and is writable); a ValueError naming it otherwise."""
    path = Path(path)
    if path.suffix.lower() not in FORMATS:
        raise ValueError(f"video path {str(path)!r}: unknown format {path.suffix!r}; "
                         f"valid formats are {list(FORMATS)}")
    parent = path.parent
    if not parent.is_dir():
        raise ValueError(f"cannot write {str(path)!r}: directory {str(parent)!r} does not exist")
    if path.is_dir() or not os.access(parent, os.W_OK) or (path.exists()
                                                           and not os.access(path, os.W_OK)):
        raise ValueError(f"cannot write {str(path)!r}: not a writable file path")
    return path


def _check_attack(attack: str) -> None:
    from rgcrl_trl.protocol import attack_names, is_attack_name

    if not is_attack_name(attack):
        raise ValueError(f"unknown attack {attack!r}; valid attacks are {attack_names()} or "
                         f"learned:<adversary checkpoint that exists>")
    if attack == "critic":
        raise ValueError("attack 'critic' needs the run's critic; videos support the attacks "
                         "that need only the policy")


def method_label(cfg: dict) -> str:
    """The method of a recipe config, as the paper's tables name it."""
    method = recipe_method(cfg)
    return LABELS.get(method, method)


def record_policies(policies, path, *, task: str, attack: str = "mixed", clean: bool = True,
                    episodes: int = 1, steps: int = 50, seed: int = 123_456, width: int = 240,
                    height: int | None = None, every: int = 2, fps: float | None = None,
                    attack_cfgs=None) -> dict:
    """Render and write one video of ``policies``, a list of ``(label, actor, normalizer,
    attack_cfg)`` on ``task``: per policy a clean panel (if ``clean``) and an ``attack`` panel
    (unless ``attack`` is ``none``/``clean``), side by side. Returns a JSON-able summary."""
    from rgcrl_trl.attacks.config import attack_from_config
    from rgcrl_trl.protocol import CLEAN_NAMES

    _check_attack(attack)
    attacked = attack not in CLEAN_NAMES
    if not (clean or attacked):
        raise ValueError(f"nothing to render: clean=False and attack={attack!r}")
    height = height if height is not None else max(2 * width // 3, 1)
    _check_size(width, height, every)
    path = check_video_path(path)                   # fail before minutes of rendering
    kw = dict(episodes=episodes, steps=steps, seed=seed, width=width, height=height, every=every)
    panels = []
    for label, actor, normalizer, attack_cfg in policies:
        if clean:
            panels.append(render_episodes(task, actor, label=f"{label}, clean", **kw))
        if attacked:
            if attack_cfg is None:
                raise ValueError(f"{label}: no `attack` config section for the {attack} attack")
            adversary = attack_from_config(attack, actor, attack_cfg, seed=seed + 1,
                                           normalizer=normalizer)
            panels.append(render_episodes(task, actor, attack=adversary,
                                          label=f"{label}, {attack} attack", **kw))
    frames = compose(panels)
    write_video(frames, path, fps if fps is not None else REAL_TIME_FPS / every)
    return {"video": str(path), "task": task, "attack": attack, "seed": seed,
            "frames": int(frames.shape[0]), "shape": list(frames.shape[1:]),
            "bytes": path.stat().st_size,
            "panels": [{"label": p.label, "successes": p.successes,
                        "robustness": p.robustness} for p in panels]}


def record_video(checkpoints, path, *, attack: str = "mixed", attack_cfg=None,
                 labels=None, **kwargs) -> dict:
    """:func:`record_policies` of recipe checkpoints or released policies
    (``models/<task>/<method>_s<seed>.pt``, read with ``weights_only=True``), all of one task;
    ``attack_cfg`` replaces their own ``attack`` sections; ``labels`` default to each
    checkpoint's method."""
    from rgcrl_trl.policy_loading import load_policy

    check_video_path(path)
    _check_attack(attack)
    checkpoints = [checkpoints] if isinstance(checkpoints, (str, Path)) else list(checkpoints)
    if labels is not None and len(labels) != len(checkpoints):
        raise ValueError(f"got {len(labels)} labels for {len(checkpoints)} checkpoints")
    policies, tasks, steps = [], set(), set()
    for i, ckpt in enumerate(checkpoints):
        if not Path(ckpt).is_file():
            raise FileNotFoundError(f"checkpoint not found: {str(ckpt)!r}")
        actor, normalizer, cfg = load_policy(ckpt)
        tasks.add(cfg["env"]["task"])
        steps.add(cfg["env"]["episode_steps"])
        label = labels[i] if labels is not None else method_label(cfg)
        policies.append((label, actor, normalizer,
                         attack_cfg if attack_cfg is not None else cfg.get("attack")))
    if len(tasks) != 1:
        raise ValueError(f"the checkpoints are of different tasks: {sorted(tasks)}")
    kwargs.setdefault("steps", max(steps))
    out = record_policies(policies, path, task=tasks.pop(), attack=attack, **kwargs)
    out["checkpoints"] = [str(c) for c in checkpoints]
    return out


def log_video_file(logger, path: str | Path, name: str = "final/video") -> bool:
    """Log a written video file to ``logger``'s wandb run (``wandb.Video`` of the file, which
    needs no encoder); returns whether it was logged (other loggers: not, the file stays)."""
    from torchrl.record.loggers import WandbLogger

    if not isinstance(logger, WandbLogger):
        return False
    import wandb

    logger.experiment.log({name: wandb.Video(str(path))})
    return True


def final_video(cfg, actor, normalizer, run_dir: str | Path, logger=None, *, seed: int = 0,
                name: str = "final_video.gif") -> dict:
    """A recipe's final video (``logger.video=true``): one test episode of the trained
    ``actor``, clean and under the mixed attack of the run's ``attack`` section, written to
    ``run_dir / name`` and logged to the wandb run (:func:`log_video_file`)."""
    from omegaconf import DictConfig, OmegaConf

    cfg = OmegaConf.to_container(cfg, resolve=True) if isinstance(cfg, DictConfig) else cfg
    attack = "mixed" if cfg.get("attack") else "none"
    out = record_policies([(method_label(cfg), actor, normalizer, cfg.get("attack"))],
                          Path(run_dir) / name, task=cfg["env"]["task"], attack=attack,
                          steps=cfg["env"]["episode_steps"], seed=seed)
    out["logged"] = log_video_file(logger, out["video"]) if logger is not None else False
    return out


def add_video_args(parser: argparse.ArgumentParser) -> None:
    """The rendering options, shared by this CLI and ``rgcrl_trl.evaluate --video``."""
    parser.add_argument("--video-episodes", type=int, default=1,
                        help="test episodes rendered, one after the other (default 1)")
    parser.add_argument("--width", type=int, default=240, help="panel width in pixels (240)")
    parser.add_argument("--every", type=int, default=2,
                        help="render every n-th step (default 2; played in real time)")


def main(argv=None) -> dict:
    """``python -m rgcrl_trl.video CKPT [CKPT ...] --out PATH [--attack mixed] [--no-clean]``."""
    from rgcrl_trl.protocol import DEFAULT_SEED, attack_names

    parser = argparse.ArgumentParser(
        prog="python -m rgcrl_trl.video",
        description="Render test episodes of recipe checkpoints or released policies, clean "
                    "and attacked side by side, to a .gif or .mp4.")
    parser.add_argument("checkpoints", nargs="+", help="checkpoint.pt, state.pt or a released "
                                                       "policy; all of one task")
    parser.add_argument("--out", required=True, help="the video file, .gif or .mp4")
    parser.add_argument("--attack", default="mixed",
                        help=f"one of {attack_names()} (default mixed; none: clean only); the "
                             f"budget is each checkpoint's own `attack` section")
    parser.add_argument("--no-clean", action="store_true", help="attacked panels only")
    parser.add_argument("--labels", default=None, help="comma-separated panel labels, one per "
                                                       "checkpoint (default: the method)")
    parser.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the test env")
    add_video_args(parser)
    args = parser.parse_args(argv)
    labels = args.labels.split(",") if args.labels else None
    try:
        out = record_video(args.checkpoints, args.out, attack=args.attack, labels=labels,
                           clean=not args.no_clean, episodes=args.video_episodes,
                           seed=args.seed, width=args.width, every=args.every)
    except (FileNotFoundError, ValueError, ImportError) as err:
        parser.exit(2, f"{parser.prog}: error: {err}\n")
    print(json.dumps(out), flush=True)
    return out


if __name__ == "__main__":
    main()
