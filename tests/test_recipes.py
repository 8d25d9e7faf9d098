"""Every recipe runs end to end on a tiny budget; its artifacts load safely."""
import importlib.util
import json
import pickle
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from rgcrl_trl.envs import make_env
from rgcrl_trl.evaluate import evaluate_policy, load_policy
from rgcrl_trl.pipeline import attacked_eval, eval_seed
from rgcrl_trl.run_files import load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
TINY = ["collector.epochs=2", "collector.episodes_per_epoch=2", "collector.learning_steps=3",
        "eval.final_episodes=2",
        "eval.episodes=1", "replay.batch_size=32", "logger.progress_bar=false", "threads=1"]


def load_module(path):
    """A script that is not a package module (a recipe, a sota-check or docs script), by path."""
    path = Path(path)
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def load_recipe(name):
    return load_module(ROOT / "recipes" / f"{name}.py")


def assert_final_is_what_the_policy_scores(run, policy=None):
    """summary.json's final figures are those ``policy`` (default: the one saved in
    checkpoint.pt) scores on the run's test episodes: clean, and under the run's attack."""
    summary = json.loads((Path(run) / "summary.json").read_text())
    cfg = OmegaConf.create(summary["config"])
    if policy is None:
        policy, _, _ = load_policy(Path(run) / "checkpoint.pt")
    env = make_env(cfg.env.task, seed=eval_seed(cfg), max_episode_steps=cfg.env.episode_steps)
    n, final = cfg.eval.final_episodes, summary["final"]
    clean = evaluate_policy(env, policy, n, cfg.env.episode_steps)
    assert (final["success_rate"], final["return"]) == (clean["success_rate"], clean["return"])
    if cfg.eval.attacked:
        attacked = attacked_eval(cfg, env, cfg.attack)["eval_attacked"](policy, n)
        assert {k: final[f"eval_attacked/{k}"] for k in attacked} == attacked
        assert attacked["robustness"] > 0                 # the attack moved the policy
    return summary


@pytest.mark.slow
@pytest.mark.parametrize("recipe", ["td3_her", "rgcrl", "rddpg_her"])
def test_recipe_runs_and_writes_artifacts(recipe, tmp_path):
    load_recipe(recipe).main([*TINY, f"logger.out_dir={tmp_path}", "logger.backend=wandb",
                              "logger.exp_name=run"])
    run = tmp_path / "run"
    summary = json.loads((run / "summary.json").read_text())
    assert summary["env_steps"] == 2 * 2 * 50
    assert [row["epoch"] for row in summary["curve"]] == [1, 2]
    assert_final_is_what_the_policy_scores(run)
    assert summary["counters"]["optim_steps"] == 4 * 3
    assert list((run / "wandb").glob("offline-run-*/run-*.wandb")), "no offline wandb run"
    ckpt = load_checkpoint(run / "checkpoint.pt")
    assert ckpt["normalizer"]["obs.count"] == 200
    actor, normalizer, cfg = load_policy(run / "checkpoint.pt")
    assert cfg["env"]["task"] == "Reach"
    assert torch.equal(actor.state_dict()["module.mlp.0.weight"],
                       ckpt["loss"]["actor_network_params.module.mlp.0.weight"])
    from rgcrl_trl.policy_loading import load_agent
    _, critic, _, _ = load_agent(run / "checkpoint.pt")  # the critic attack's critic
    key = "value_network_params" if recipe == "rddpg_her" else "qvalue_network_params"
    w = ckpt["loss"][f"{key}.module.mlp.0.weight"]
    assert torch.equal(critic.state_dict()["module.mlp.0.weight"], w if w.ndim == 2 else w[0])


@pytest.mark.slow
def test_rgcrl_recipe_trains_with_the_robustness_term_on_desired_goals(tmp_path):
    """rgcac.robust_goals=desired end to end: the HER batches carry the flag, the loss-side
    attack and f run on the un-relabelled rows, and the run reports a finite f."""
    load_recipe("rgcrl").main([*TINY, f"logger.out_dir={tmp_path}", "logger.backend=csv",
                               "logger.exp_name=run", "rgcac.robust_goals=desired"])
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["config"]["rgcac"]["robust_goals"] == "desired"
    f = summary["curve"][-1]["train/f_mean"]
    assert 0 < f < float("inf")


@pytest.mark.slow
def test_sac_recipe_runs_and_its_stochastic_actor_reloads(tmp_path):
    """sac_her's actor is a ProbabilisticActor: load_policy (deterministic actor) does not
    apply; the checkpoint rebuilds it with make_sac_actor."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from rgcrl_trl.envs import make_env
    from rgcrl_trl.models import InputNormalizer, make_sac_actor

    run = load_recipe("sac_her").main([*TINY, f"logger.out_dir={tmp_path}",
                                       "logger.backend=none", "logger.exp_name=run"])
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert [row["epoch"] for row in summary["curve"]] == [1, 2]
    assert summary["counters"]["optim_steps"] == 4 * 3
    assert_final_is_what_the_policy_scores(tmp_path / "run", run.evaluation.policy)
    assert 0.0 < summary["curve"][-1]["train/alpha"] < 1.0  # the temperature is tuned
    ckpt = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert ckpt["normalizer"]["obs.count"] == 200
    assert "optimizer" in ckpt["stepper"]
    env = make_env("Reach", seed=0)
    normalizer = InputNormalizer(6, 3)
    normalizer.load_state_dict(ckpt["normalizer"])
    actor = make_sac_actor(env, normalizer)
    actor.load_state_dict(ckpt["actor"])
    td = env.reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        torch.testing.assert_close(actor(td.clone())["action"],
                                   run.evaluation.policy(td.clone())["action"])


@pytest.mark.slow
def test_same_seed_same_training(tmp_path):
    recipe = load_recipe("td3_her")
    weights = []
    for name in ("a", "b"):
        recipe.main([*TINY, f"logger.out_dir={tmp_path}", "logger.backend=none",
                     f"logger.exp_name={name}"])
        weights.append(load_checkpoint(tmp_path / name / "checkpoint.pt")["loss"])
    assert weights[0].keys() == weights[1].keys()
    for key in weights[0]:
        assert torch.equal(weights[0][key], weights[1][key]), key


class _Evil:
    def __reduce__(self):
        return (print, ("owned",))


def test_malicious_checkpoint_is_refused(tmp_path):
    path = tmp_path / "evil.pt"
    with open(path, "wb") as fh:
        pickle.dump({"format": 1, "actor": _Evil()}, fh)
    with pytest.raises(ValueError, match="refusing to load"):
        load_checkpoint(path)
    with pytest.raises(FileNotFoundError, match="missing.pt"):
        load_checkpoint(tmp_path / "missing.pt")
