"""The sota-check scripts' fast parts: the ablation variants' configs, the audit's table."""
from pathlib import Path

import pytest

from rgcrl_trl.config import load_config, validate_rgcrl
from test_recipes import load_module, load_recipe

ROOT = Path(__file__).resolve().parents[1]
RGCRL_CFG = ROOT / "recipes" / "config_rgcrl.yaml"


def script(name):
    return load_module(ROOT / "sota-check" / f"{name}.py")


def test_every_ablation_variant_is_a_valid_rgcrl_config():
    """sota-check/ablations.py: each variant's overrides load and validate (no typo waits
    for a training to fail), and the variants differ from each other."""
    ablations = script("ablations")
    configs = {}
    for name, overrides in ablations.VARIANTS.items():
        cfg = validate_rgcrl(load_config(RGCRL_CFG, overrides))
        configs[name] = (cfg.attack.omega, cfg.rgcac.lr_lambda, cfg.rgcac.lambda_init,
                         cfg.rgcac.beta, cfg.rgcac.train_attack, cfg.rgcac.robust_goals)
    assert len(set(configs.values())) == len(configs)
    assert configs["fixed_lambda10"][1:3] == (0.0, 10.0)


def test_audit_table_pools_seeds_and_gives_the_ratio():
    audit = script("audit")

    def ev(successes, f):
        return {"attacked": [{"successes": successes, "robustness_per_episode": f}]}
    results = {("td3_her", "mixed"): [ev([1.0, 1.0], [0.08, 0.10]), ev([1.0, 0.0], [0.12, 0.10])],
               ("rgcrl", "mixed"): [ev([1.0, 1.0], [0.01, 0.01])]}
    text = audit.table(results, ["mixed", "random"])
    rows = {line.split("|")[1].strip(): line for line in text.splitlines()[2:]}
    assert "| 2 | 0.750 | 0.1000 ± 0.0141 | - | - |" in rows["td3_her"]
    assert rows["td3_her f / RGCRL f"].count("|") == rows["td3_her"].count("|")
    assert "10.0x" in rows["td3_her f / RGCRL f"]
    assert [m for m, _, _ in audit.models("Reach")][:1] == ["rddpg_her"]


def test_the_adversaries_commands_are_valid_adversary_configs(tmp_path):
    """sota-check/adversaries.py: every set's training overrides validate, with the victim's
    seed and the set's budget and reward."""
    adversaries = script("adversaries")
    recipe = load_recipe("adversary")
    for name, output_map in (("x1_failure", "project"), ("x4_distance", "project"),
                             ("x1_failure_sharpen", "sharpen"), ("x1_divergence_sharpen", "sharpen"),
                             ("x1_failure_director", "director")):
        m = adversaries.SET.match(name)
        cmd = adversaries.train_command("Push", "rgcrl_s0", m["scale"], m["reward"], 3,
                                        tmp_path / name / "rgcrl_s0", m["map"])
        cfg = recipe.validate_adversary(load_config(recipe.CONFIG, cmd[2:]))
        assert (cfg.env.task, cfg.env.seed, cfg.adversary.budget_scale, cfg.adversary.reward,
                cfg.collector.epochs, cfg.resume, cfg.adversary.output_map) == (
            "Push", 0, float(m["scale"]), m["reward"], 3, False, output_map)
    assert adversaries.SET.match("x2_fear") is None


@pytest.mark.slow
def test_breakdown_pools_each_multiple_over_seeds_and_draws_the_figure(tmp_path):
    """sota-check/breakdown.py: per (method, multiple) the episodes of every seed are pooled,
    multiples stay apart, and the figure is written; bad multiples are refused by name."""
    import pytest

    breakdown = script("breakdown")

    def ev(per_scale):
        return {"attacked": [{"scale": s, "successes": succ, "robustness_per_episode": f,
                              "delta_m": 0.0015 * s} for s, succ, f in per_scale]}
    results = {"td3_her": [ev([(1.0, [1.0, 1.0], [0.1, 0.1]), (4.0, [0.0, 1.0], [0.4, 0.6])]),
                           ev([(1.0, [1.0, 0.0], [0.1, 0.3]), (4.0, [0.0, 0.0], [0.5, 0.5])])],
               "rgcrl": [ev([(1.0, [1.0, 1.0], [0.01, 0.01])])]}
    rows = breakdown.pool(results, "Reach")
    by = {(r["method"], r["scale"]): r for r in rows}
    assert set(by) == {("td3_her", 1.0), ("td3_her", 4.0), ("rgcrl", 1.0)}
    assert by["td3_her", 4.0]["episodes"] == 4 and by["td3_her", 4.0]["seeds"] == 2
    assert abs(by["td3_her", 4.0]["success"] - 0.25) < 1e-12
    assert abs(by["td3_her", 1.0]["robustness"] - 0.15) < 1e-12
    assert by["td3_her", 4.0]["delta_m"] == 0.006  # the budget at that multiple is kept
    assert "| td3_her | 4 | 2 | 4 | 0.250 ± 0.433 | 0.5000 ± 0.0707 |" in breakdown.table(rows)
    from rgcrl_trl.sweep.figures import plot_budget
    plot_budget(rows, tmp_path / "b.png", attack="strongest", log_x=True)
    assert (tmp_path / "b.png").stat().st_size > 1000
    for bad in ("1,-2", "x"):
        with pytest.raises(SystemExit):
            breakdown.main(["--scales", bad, "--dry-run"])


def test_breakdown_reads_another_policy_folder_and_refuses_a_missing_one(tmp_path, capsys):
    """--models DIR: the policies of DIR/<task>/ (an ablation's, say) are the ones evaluated,
    not models/'s; a folder that is not there is refused by name before any work."""
    import shutil

    breakdown, audit = script("breakdown"), script("audit")
    (tmp_path / "Reach").mkdir()
    shutil.copy(ROOT / "models" / "Reach" / "td3_her_s0.pt", tmp_path / "Reach" / "td3_her_s4.pt")
    assert [(m, s) for m, s, _ in audit.select("Reach", None, None, tmp_path)] == [("td3_her", 4)]
    assert breakdown.main(["--task", "Reach", "--models", str(tmp_path), "--dry-run",
                           "--out", str(tmp_path / "out")]) == 0
    cmds = capsys.readouterr().out.strip().splitlines()
    assert len(cmds) == 1 and str(tmp_path / "Reach" / "td3_her_s4.pt") in cmds[0]
    assert "--seed 123460" in cmds[0]
    with pytest.raises(SystemExit):
        breakdown.main(["--task", "Reach", "--models", str(tmp_path / "nope"), "--dry-run"])
    assert "nope" in capsys.readouterr().err


@pytest.mark.slow
def test_goal_shift_measures_f_on_the_same_states_under_three_goals():
    """sota-check/goal_shift.py: one episode of a released policy, f on its 50 states with
    the desired, a future-achieved and the final achieved goal; the last two coincide at the
    episode's last state (same goal there)."""
    import pytest

    shift = script("goal_shift")
    out = shift.goal_shift(str(ROOT / "models" / "Reach" / "td3_her_s0.pt"), episodes=1,
                           env_seed=7)
    assert list(out) == ["desired goal", "HER future goal", "final achieved goal"]
    for f in out.values():
        assert f.shape == (50,) and bool((f >= 0).all()) and bool(f.isfinite().all())
    assert abs(float(out["HER future goal"][-1] - out["final achieved goal"][-1])) < 1e-6
    with pytest.raises(SystemExit):
        shift.main(["x.pt", "--episodes", "0"])


@pytest.mark.slow
def test_saturation_tells_a_collapsed_bang_bang_actor_from_a_smooth_one(tmp_path, capsys):
    """sota-check/saturation.py on two released Push policies, one clean test episode each:
    TD3-HER s1 (collapsed at the action bounds in training) is saturated on every component,
    RGCRL s1 on almost none; bad arguments are refused by name."""
    import json

    sat = script("saturation")
    out = tmp_path / "sat.json"
    sat.main(["--task", "Push", "--methods", "td3_her,rgcrl", "--seeds", "1", "--episodes", "1",
              "--json", str(out)])
    rows = {Path(r["path"]).stem: r for r in json.loads(out.read_text())}
    assert rows["td3_her_s1"]["saturated"] == 1.0 and rows["td3_her_s1"]["clean_success"] == 0.0
    assert rows["rgcrl_s1"]["saturated"] < 0.2 and len(rows["rgcrl_s1"]["saturated_per_dim"]) == 3
    assert rows["rgcrl_s1"]["mean_abs_action"] < rows["td3_her_s1"]["mean_abs_action"]
    for bad, match in ((["--task", "Push", "--bound", "1"], "--bound"),
                       (["--task", "Push", "--paths", "x.pt"], "one of the two"),
                       (["--paths", str(tmp_path / "none.pt")], "no such file"),
                       (["--paths", "HEAD:models/Push/none.pt"], "no such file")):
        with pytest.raises(SystemExit):
            sat.main(bad)
        assert match in capsys.readouterr().err


def test_grasp_splits_success_by_goal_height_and_refuses_a_task_without_lifting(capsys):
    """sota-check/grasp.py: a pushing policy (table goals solved, air goals not, the object
    never lifted) is told apart by the per-height split; a Reach policy is refused by name."""
    grasp = script("grasp")
    heights = [0.0, 0.0, 0.002, 0.03, 0.04, 0.08, 0.15, 0.19]
    lifts = [0.0, 0.001, 0.0, 0.0, 0.02, 0.0, 0.12, 0.0]
    successes = [1, 1, 0, 1, 0, 0, 1, 0]
    out = grasp.split(heights, lifts, successes)
    assert out["episodes"] == 8 and out["success"] == pytest.approx(4 / 8)
    assert out["bins"]["table"] == {"episodes": 3, "success": pytest.approx(2 / 3)}
    assert out["bins"]["low air"] == {"episodes": 2, "success": pytest.approx(0.5)}
    assert out["bins"]["high air"] == {"episodes": 3, "success": pytest.approx(1 / 3)}
    assert out["lifted_share"] == pytest.approx(2 / 8)
    assert out["mean_max_lift"] == pytest.approx(sum(lifts) / 8)
    assert grasp.split([0.1], [0.0], [0])["bins"]["table"] == {"episodes": 0, "success": None}
    with pytest.raises(ValueError, match="equal non-empty"):
        grasp.split([0.0, 0.1], [0.0], [1])
    with pytest.raises(SystemExit):
        grasp.main(["--task", "Reach", "--seeds", "0", "--episodes", "1"])
    assert "'Reach'" in capsys.readouterr().err
