"""Table II's test protocol: clean vs attacked replays, budget scales, the checkpoint CLI."""
import json
import re
from pathlib import Path

import pytest
import torch
from tensordict.nn import TensorDictModule

from rgcrl_trl.config import load_config
from rgcrl_trl.envs import make_env
from rgcrl_trl.evaluate import (attack_from_config, attacked_at, evaluate_checkpoint,
                                evaluate_policy, evaluate_under_attack, load_policy, main,
                                parse_scales)
from rgcrl_trl.logger import cfg_to_dict
from rgcrl_trl.models import make_actor_critic
from rgcrl_trl.run_files import CHECKPOINT_FORMAT

ROOT = Path(__file__).resolve().parents[1]
ATTACK_CFG = cfg_to_dict(load_config(ROOT / "recipes" / "config_td3_her.yaml", []).attack)


class _Reacher(torch.nn.Module):
    """A scripted P-controller ``a = tanh(k (g - x_ee))``: with k = 0.6 it reaches some goals
    of Reach within 50 steps and misses others, and it is differentiable in ``x``."""

    def __init__(self, gain: float = 0.6):
        super().__init__()
        self.gain = gain

    def forward(self, observation, desired_goal):
        return torch.tanh(self.gain * (desired_goal - observation[..., :3]))


def reacher(gain=0.6):
    return TensorDictModule(_Reacher(gain), in_keys=["observation", "desired_goal"],
                            out_keys=["action"])


@pytest.mark.slow
def test_scale_zero_replays_the_clean_episodes():
    """Same env seed, zero budget: the attacked path sees s~ = s, so f = 0 at every step and
    every episode ends as it did clean (the policy succeeds on some, fails on others)."""
    policy = reacher()
    clean = evaluate_policy(make_env("Reach", seed=3), policy, 6, 50, per_episode=True)
    attack = attack_from_config("mixed", policy, ATTACK_CFG, scale=0.0, seed=1)
    zero = evaluate_under_attack(make_env("Reach", seed=3), policy, attack, 6, 50,
                                 per_episode=True)
    assert 0 < sum(clean["successes"]) < 6, "the test needs both outcomes"
    assert zero["successes"] == clean["successes"]
    assert zero["robustness_per_episode"] == [0.0] * 6
    assert zero["robustness"] == 0.0
    assert zero["success_rate"] == pytest.approx(clean["success_rate"])


@pytest.mark.slow
def test_robustness_grows_with_the_budget():
    """The white-box attack's f (Eq. 4) rises with the budget multiple (same episodes)."""
    policy = reacher()
    f = []
    for scale in (0.5, 1.0, 2.0, 4.0):
        attack = attack_from_config("whitebox", policy, ATTACK_CFG, scale=scale, seed=0)
        env = make_env("Reach", seed=5, max_episode_steps=15)
        f.append(evaluate_under_attack(env, policy, attack, 2, 15)["robustness"])
    assert all(a < b for a, b in zip(f, f[1:])), f
    assert f[-1] > 4 * f[0]  # roughly linear in the budget for this smooth policy


def test_attack_from_config_scales_every_budget():
    policy = reacher()
    wb = attack_from_config("whitebox", policy, ATTACK_CFG, scale=2.0, seed=0)
    assert wb.perturbation.delta_m == pytest.approx(2 * ATTACK_CFG["delta_m"])
    assert wb.perturbation.delta_a == pytest.approx(2 * ATTACK_CFG["delta_a"])
    assert wb.steps == ATTACK_CFG["whitebox_steps"]
    mixed = attack_from_config("mixed", policy, ATTACK_CFG, scale=0.5, seed=0)
    assert mixed.whitebox.perturbation.delta_a == pytest.approx(0.5 * ATTACK_CFG["delta_a"])
    assert mixed.blackbox.perturbation.delta_m == pytest.approx(0.5 * ATTACK_CFG["delta_m"])
    assert attack_from_config("pgd", policy, ATTACK_CFG, scale=2.0, normalizer=torch.ones(6),
                              eps=0.1).eps == pytest.approx(0.2)
    with pytest.raises(ValueError, match="valid attacks are .*whitebox"):
        attack_from_config("fgsm", policy, ATTACK_CFG)
    with pytest.raises(ValueError, match="budget scale must be .* -1"):
        attack_from_config("random", policy, ATTACK_CFG, scale=-1.0)
    with pytest.raises(ValueError, match="needs critic"):
        attack_from_config("critic", policy, ATTACK_CFG)
    with pytest.raises(ValueError, match="lacks .*omega"):
        attack_from_config("mixed", policy, {"delta_m": 0.1, "delta_a": 0.1})


def test_parse_scales():
    assert parse_scales("0,0.5,1,2") == [0.0, 0.5, 1.0, 2.0]
    for bad, msg in (("1,-0.5", "'-0.5' must be"), ("1,x", "'x' is not a number"),
                     ("1,1.0", "given twice"), ("nan", "must be a finite")):
        with pytest.raises(ValueError, match=msg):
            parse_scales(bad)


@pytest.fixture
def checkpoint(tmp_path):
    """A recipe-format checkpoint of an untrained actor (normaliser fitted on a rollout)."""
    def make(with_attack=True):
        cfg = cfg_to_dict(load_config(ROOT / "recipes" / "config_td3_her.yaml",
                                      ["env.episode_steps=10"]))
        if not with_attack:
            del cfg["attack"]
        env = make_env("Reach", seed=0, max_episode_steps=10)
        actor, _, normalizer = make_actor_critic(env)
        normalizer.update(env.rollout(20, break_when_any_done=False))
        path = tmp_path / ("ckpt.pt" if with_attack else "old.pt")
        torch.save({"format": CHECKPOINT_FORMAT, "config": cfg, "actor": actor.state_dict(),
                    "normalizer": normalizer.state_dict()}, path)
        return path
    return make


@pytest.mark.slow
def test_cli_writes_clean_and_per_scale_results(checkpoint, tmp_path, capsys):
    out = tmp_path / "eval.json"
    main([str(checkpoint()), "--attack", "mixed", "--budget-scales", "0,1,2", "--episodes",
          "3", "--budget-episodes", "2", "--seed", "7", "--json", str(out)])
    result = json.loads(out.read_text())
    assert result["attack"] == "mixed" and result["attack_source"] == "checkpoint"
    assert result["attack_config"]["delta_a"] == ATTACK_CFG["delta_a"]
    assert len(result["clean"]["successes"]) == 3
    rows = {r["scale"]: r for r in result["attacked"]}
    assert sorted(rows) == [0.0, 1.0, 2.0]
    assert [rows[s]["episodes"] for s in (0.0, 1.0, 2.0)] == [2, 3, 2]  # scale 1: --episodes
    assert rows[2.0]["delta_m"] == pytest.approx(2 * ATTACK_CFG["delta_m"])
    assert rows[0.0]["robustness"] == 0.0 and rows[1.0]["robustness"] > 0.0
    assert rows[0.0]["successes"] == result["clean"]["successes"][:2]
    for r in rows.values():
        assert len(r["successes"]) == len(r["robustness_per_episode"]) == r["episodes"]
        assert r["robustness"] == pytest.approx(sum(r["robustness_per_episode"]) / r["episodes"])
    assert "successes" not in capsys.readouterr().out  # the printed summary is short
    assert attacked_at(result) is rows[1.0] and attacked_at(result, 2.0) is rows[2.0]
    assert attacked_at(result, 4.0) is None and attacked_at({"clean": {}}) is None


def test_cli_clean_only_by_default(checkpoint):
    result = main([str(checkpoint()), "--episodes", "2"])
    assert result["attack"] == "none" and result["attacked"] == []
    assert result["clean"]["episodes"] == 2


@pytest.mark.parametrize("args, msg", [
    (["--attack", "fgsm"], "unknown attack 'fgsm'; valid attacks are .*'mixed'"),
    (["--budget-scales", "0,-1"], "budget scale '-1' must be a finite number >= 0"),
    (["--episodes", "0"], "--episodes must be a positive integer"),
])
def test_cli_rejects_bad_arguments(checkpoint, args, msg, capsys):
    with pytest.raises(SystemExit) as exc:
        main([str(checkpoint()), *args])
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert re.search(msg, err), err


@pytest.mark.slow
def test_cli_missing_or_old_checkpoint_is_a_clear_error(checkpoint, tmp_path, capsys):
    with pytest.raises(SystemExit):
        main([str(tmp_path / "missing.pt"), "--attack", "mixed"])
    assert "checkpoint not found" in capsys.readouterr().err
    old = checkpoint(with_attack=False)
    with pytest.raises(SystemExit):
        main([str(old), "--attack", "mixed", "--episodes", "1"])
    err = capsys.readouterr().err
    assert "has no 'attack' config section" in err and "Traceback" not in err
    result = main([str(old), "--attack", "random", "--episodes", "1", "--attack-config",
                   str(ROOT / "recipes" / "config_td3_her.yaml")])
    assert result["attack_source"].endswith("config_td3_her.yaml")


@pytest.mark.slow
def test_a_runs_state_pt_is_evaluated_like_its_checkpoint(tmp_path):
    """A run in progress has only state.pt: load_policy rebuilds the same actor and normaliser
    from it as from the checkpoint.pt the same run writes at its end."""
    import sys
    sys.path.insert(0, str(Path(__file__).parent))
    from test_recipes import TINY, load_recipe

    from rgcrl_trl.policy_loading import load_policy_weights
    from rgcrl_trl.run_files import load_checkpoint
    from rgcrl_trl.evaluate import load_policy

    load_recipe("rgcrl").main([*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}",
                               "logger.exp_name=run", "checkpoint.keep_state=true"])
    run = tmp_path / "run"
    a_ckpt, n_ckpt, cfg = load_policy(run / "checkpoint.pt")
    a_state, n_state, cfg_state = load_policy(run / "state.pt")
    assert cfg_state == cfg
    for (k, v), (k2, v2) in zip(a_ckpt.state_dict().items(), a_state.state_dict().items()):
        assert k == k2 and torch.equal(v, v2), k
    for k, v in n_ckpt.state_dict().items():
        assert torch.equal(v, n_state.state_dict()[k]), k
    weights = load_policy_weights(run / "state.pt")
    assert weights["env_steps"] == load_checkpoint(run / "state.pt", kind="state")["trainer"][
        "state"]["collected_frames"] > 0
    out = evaluate_checkpoint(run / "state.pt", attack="mixed", episodes=1)
    assert out["task"] == "Reach" and len(out["attacked"]) == 1
    with pytest.raises(ValueError, match="is not an rgcrl-trl checkpoint or state"):
        torch.save({"format": CHECKPOINT_FORMAT, "kind": "other"}, tmp_path / "x.pt")
        load_policy(tmp_path / "x.pt")


@pytest.mark.slow
def test_recipe_evaluation_depends_on_the_weights_and_test_seed_only():
    """The recipes' per-epoch (and final) evaluations re-seed the evaluation env: the same
    policy gets the same clean and attacked figures whatever ran on that env before (an
    earlier evaluation, a resumed run's replayed epochs). Without the re-seed they drift."""
    from rgcrl_trl.pipeline import attacked_eval, eval_seed
    from rgcrl_trl.training import EpochEvaluation

    cfg = load_config(ROOT / "recipes" / "config_rgcrl.yaml", [])
    policy = reacher()

    def hook(env, seed):
        return EpochEvaluation(env, policy, episodes=3, episode_steps=50, episodes_per_epoch=1,
                               extra=attacked_eval(cfg, env, cfg.attack), verbose=False,
                               seed=seed)

    env = make_env("Reach", seed=eval_seed(cfg))
    ev = hook(env, eval_seed(cfg))
    first = ev(None)
    evaluate_policy(env, policy, 2, 50)          # the env used for something else in between
    second = ev(None)
    keys = [k for k in first if k.startswith(("eval/", "eval_attacked/"))]
    assert keys and all(first[k] == second[k] for k in keys)
    drifting = EpochEvaluation(make_env("Reach", seed=eval_seed(cfg)), policy, episodes=3,
                               episode_steps=50, episodes_per_epoch=1, verbose=False)
    a, b = drifting(None), drifting(None)
    assert a["eval/return"] != b["eval/return"]


def _tiny_checkpoint(tmp_path, method: str):
    """A real recipe checkpoint of ``method`` from the tiniest run (tests/test_recipes.py)."""
    from test_recipes import load_recipe

    tiny = ["collector.epochs=1", "collector.episodes_per_epoch=1", "collector.learning_steps=2",
            "eval.final_episodes=1", "eval.episodes=1", "replay.batch_size=16",
            "logger.backend=none", "eval.attacked=false", "logger.progress_bar=false",
            f"logger.out_dir={tmp_path}", f"logger.exp_name={method}"]
    load_recipe(method).main(tiny)
    return tmp_path / method / "checkpoint.pt"


@pytest.mark.slow
@pytest.mark.parametrize("method", ["td3_her", "sac_her", "rddpg_her", "rgcrl"])
def test_released_policy_loads_and_acts_like_its_checkpoint(tmp_path, method):
    """models/<task>/<method>_s<seed>.pt: actor + normaliser + config + commit, small, loaded by
    load_policy (weights_only) to the same actions as the checkpoint it came from."""
    from rgcrl_trl.export import export_policy
    from rgcrl_trl.policy_loading import load_agent as load_with_critic

    ckpt = _tiny_checkpoint(tmp_path, method)
    recorded = torch.load(ckpt, weights_only=True)["commit"]  # recipes record their code
    dst = tmp_path / "models" / "Reach" / f"{method}_s0.pt"
    # (outside a git checkout nothing is recorded and the commit must be given)
    meta = export_policy(ckpt, dst, commit=None if recorded else "abc1234", evaluation={
        "episodes": 1, "seed": 7, "clean": {"success_rate": 1.0}, "attack": "mixed",
        "attacked": [{"scale": 1.0, "success_rate": 1.0, "robustness": 0.01,
                      "delta_m": 0.0015, "delta_a": 0.0015}]})
    assert meta["method"] == method and meta["task"] == "Reach" and meta["env_steps"] == 50
    assert meta["evaluation"]["robustness"] == 0.01 and meta["commit"]
    assert dst.stat().st_size < ckpt.stat().st_size / 2           # no critic, no optimiser
    a, _, _ = load_policy(ckpt)
    b, _, cfg = load_policy(dst)
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    td = make_env("Reach", seed=1).reset()
    with set_exploration_type(ExplorationType.DETERMINISTIC):   # SAC-HER: its mode
        torch.testing.assert_close(a(td.clone())["action"], b(td.clone())["action"])
    assert cfg["env"]["task"] == "Reach"
    with pytest.raises(ValueError, match="released policy"):
        load_with_critic(dst)
