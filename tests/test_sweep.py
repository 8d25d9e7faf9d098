"""The sweep: commands, skipping finished work, pooled Table II statistics, report, Ray path."""
import csv
import json
import math
import os
import sys
import types
from pathlib import Path

import pytest

from rgcrl_trl import sweep
from rgcrl_trl.sweep import EvalSettings, Run, execute, planning

ROOT = Path(__file__).resolve().parents[1]
TINY = ["collector.epochs=2", "collector.episodes_per_epoch=2", "collector.learning_steps=3",
        "eval.final_episodes=2", "eval.episodes=1", "replay.batch_size=32",
        "logger.backend=none", "eval.attacked=false"]  # tests/test_recipes.py's tiny budget


def fake_eval(run: Run, settings: EvalSettings, successes, robustness, budget=None):
    """Write an eval JSON as ``rgcrl_trl.evaluate`` does (scale 1: the given lists)."""
    budget = budget or {}
    attacked = []
    for scale in settings.budget_scales:
        s, r = (successes, robustness) if scale == 1.0 else budget.get(scale, ([1.0], [0.0]))
        attacked.append({"scale": scale, "episodes": len(s), "delta_m": 0.002 * scale,
                         "delta_a": 0.002 * scale, "successes": s, "robustness_per_episode": r})
    result = {"attack": settings.attack, "episodes": settings.episodes,
              "budget_episodes": settings.budget_episodes or settings.episodes,
              "seed": settings.seed(run), "attack_config": sweep.recipe_attack_section(run.method),
              "clean": {"episodes": len(successes), "successes": [1.0] * len(successes)},
              "attacked": attacked}
    run.dir.mkdir(parents=True, exist_ok=True)
    run.eval_json(settings.attack).write_text(json.dumps(result))


def fake_training(run: Run, curve=((1, 0.5), (2, 1.0))):
    run.dir.mkdir(parents=True, exist_ok=True)
    run.checkpoint.write_bytes(b"")
    run.summary.write_text(json.dumps({"config": {"attack": {}}, "curve": [
        {"epoch": e, "eval/success_rate": v} for e, v in curve]}))


class FakeRunner:
    """Stands for the subprocesses: training writes the run's files, evaluation its JSON."""

    def __init__(self, settings):
        self.settings, self.calls = settings, []

    def __call__(self, cmd, log, after=0):
        if after != 0:
            return after
        self.calls.append(cmd)
        if "rgcrl_trl.evaluate" in cmd:
            run = next(r for r in self.runs if str(r.checkpoint.resolve()) in cmd)
            fake_eval(run, self.settings, [1.0, 0.0], [0.1, 0.2])
        else:
            name = next(a.split("=", 1)[1] for a in cmd if a.startswith("logger.exp_name="))
            fake_training(next(r for r in self.runs if r.name == name))
        return 0


def test_train_command_is_the_recipe_with_the_runs_keys():
    cmd = planning._train_command("td3_her", "Push", 3, Path("out"), ["collector.epochs=5"])
    assert cmd[0] == sys.executable and cmd[1] == str(ROOT / "recipes" / "td3_her.py")
    assert {"env.task=Push", "env.seed=3", "logger.exp_name=td3_her_Push_s3", "threads=1",
            f"logger.out_dir={Path('out').resolve()}", "logger.progress_bar=false"} <= set(cmd)
    assert cmd[-1] == "collector.epochs=5"  # overrides come last
    with pytest.raises(ValueError, match="unknown method 'ppo'; valid methods are .*'rgcrl'"):
        planning._train_command("ppo", "Reach", 0, "out")


def test_a_stopped_run_is_resumed_not_retrained(tmp_path):
    assert "resume=true" not in planning._train_command("rgcrl", "Push", 0, tmp_path)
    (tmp_path / "rgcrl_Push_s0").mkdir()
    (tmp_path / "rgcrl_Push_s0" / "state.pt").write_bytes(b"")
    assert "resume=true" in planning._train_command("rgcrl", "Push", 0, tmp_path)


def test_overrides_are_checked():
    assert sweep.check_overrides(["collector.epochs=3"]) == ["collector.epochs=3"]
    with pytest.raises(ValueError, match="'env.seed=4' sets 'env.seed'"):
        sweep.check_overrides(["env.seed=4"])
    with pytest.raises(ValueError, match="not of the form key=value"):
        sweep.check_overrides(["epochs"])


def test_pooled_std_is_over_seeds_times_episodes(tmp_path):
    """Seed 0 has 4 episodes, seed 1 has 2: the pool has 6 values, each weighs the same
    (not the mean of the two per-seed stds, nor the std of the two seed means)."""
    settings = EvalSettings(budget_scales=(1.0,))
    runs = [Run("td3_her", "Reach", s, tmp_path) for s in (0, 1)]
    fake_eval(runs[0], settings, [1.0, 1.0, 0.0, 1.0], [0.1, 0.2, 0.3, 0.5])
    fake_eval(runs[1], settings, [1.0, 0.0], [0.25, 0.35])
    (row,) = sweep.table2_rows(sweep.collect(runs))
    assert row["seeds"] == 2 and row["episodes"] == 6
    assert row["success"] == pytest.approx(4 / 6)
    assert row["success_std"] == pytest.approx(math.sqrt(4 / 6 * 2 / 6))  # 0.4714
    # robustness: mean 0.283333, squared deviations sum to 0.0933333 over 6 values
    assert row["robustness"] == pytest.approx(1.7 / 6)
    assert row["robustness_std"] == pytest.approx(math.sqrt(0.28 / 3 / 6))  # 0.1247
    assert row["paper_success"] == 0.995 and row["paper_robustness_std"] == 0.058
    # the spread over seeds: each seed's own mean, and the std of the two means
    assert row["success_by_seed"] == "0.75 0.5" and row["success_seed_std"] == pytest.approx(0.125)
    assert row["robustness_by_seed"] == "0.275 0.3"
    assert row["robustness_seed_std"] == pytest.approx(0.0125)
    # the paper's success stds are exactly the pooled Bernoulli std sqrt(p (1 - p))
    for (_, _), paper in sweep.PAPER_TABLE2.items():
        p, std = paper["success"]
        assert std == pytest.approx(math.sqrt(p * (1 - p)), abs=1.5e-3)


@pytest.mark.slow
def test_rerun_skips_finished_runs(tmp_path, monkeypatch):
    settings = EvalSettings(episodes=2, budget_scales=(0.0, 1.0))
    runs = [Run(m, "Reach", s, tmp_path) for m in ("td3_her", "rgcrl") for s in (0, 1)]
    fake_training(runs[0])  # finished earlier, not evaluated
    fake_training(runs[1])
    fake_eval(runs[1], settings, [1.0], [0.1])  # finished and evaluated
    runner = FakeRunner(settings)
    runner.runs = runs
    jobs, notes = sweep.plan(runs, settings)
    assert notes == ["td3_her_Reach_s1: finished and evaluated, skipped"]
    assert [[step for step, _, _ in j.steps] for j in jobs] == [["eval"], ["train", "eval"],
                                                                ["train", "eval"]]
    status = sweep.execute_local(jobs, settings, runner=runner)
    assert len(runner.calls) == 5 and set(status.values()) == {0}
    runner.calls.clear()
    jobs, _ = sweep.plan(runs, settings)
    assert jobs == [] and sweep.execute_local(jobs, settings, runner=runner) == {}
    assert runner.calls == []
    # other evaluation settings: evaluated again, not trained again
    jobs, _ = sweep.plan(runs, EvalSettings(episodes=3, budget_scales=(0.0, 1.0)))
    assert [[step for step, _, _ in j.steps] for j in jobs] == [["eval"]] * 4


def test_failed_training_skips_its_evaluation(tmp_path):
    settings = EvalSettings(episodes=1, budget_scales=(1.0,))
    run = Run("td3_her", "Reach", 0, tmp_path)
    calls = []
    jobs, _ = sweep.plan([run], settings)
    status = sweep.execute_local(jobs, settings, runner=lambda cmd, log: calls.append(cmd) or 3)
    assert status == {"td3_her_Reach_s0.train": 3, "td3_her_Reach_s0.eval": -1}
    assert len(calls) == 1


def test_eval_uses_the_recipes_current_attack_and_redoes_a_stale_one(tmp_path):
    """Default: every model is tested under its recipe's attack section as it is now, and an
    eval JSON made under another (an older default) no longer counts as done."""
    settings = EvalSettings(episodes=5, budget_scales=(0.0, 1.0), budget_episodes=2)
    run = Run("td3_her", "Reach", 0, tmp_path)
    fake_training(run)
    cmd = planning._eval_command(run, settings)
    assert cmd[cmd.index("--attack-config") + 1].endswith("recipes/config_td3_her.yaml")
    fake_eval(run, settings, [1.0], [0.1])
    assert sweep.is_evaluated(run, settings)
    stale = json.loads(run.eval_json("mixed").read_text())
    stale["attack_config"] = {**stale["attack_config"], "delta_m": 0.002, "step_rule": "normalized"}
    run.eval_json("mixed").write_text(json.dumps(stale))
    assert not sweep.is_evaluated(run, settings)
    assert sweep.is_evaluated(run, EvalSettings(episodes=5, budget_scales=(0.0, 1.0),
                                                budget_episodes=2, attack_from="checkpoint"))


def test_an_eval_saved_before_a_field_existed_counts_if_the_field_is_at_its_old_value(tmp_path):
    """``whitebox_candidates`` came after the Push evaluations; at 1 it builds the attack they
    ran, so they are not redone. At another value they are."""
    settings = EvalSettings(episodes=5, budget_scales=(0.0, 1.0), budget_episodes=2)
    run = Run("td3_her", "Reach", 0, tmp_path)
    fake_training(run)
    fake_eval(run, settings, [1.0], [0.1])
    result = json.loads(run.eval_json("mixed").read_text())
    assert result["attack_config"]["whitebox_candidates"] == 1
    del result["attack_config"]["whitebox_candidates"]
    run.eval_json("mixed").write_text(json.dumps(result))
    assert sweep.is_evaluated(run, settings)
    result["attack_config"]["blackbox_candidates"] = 256  # older still: the class default then
    del result["attack_config"]["whitebox_restarts"]
    run.eval_json("mixed").write_text(json.dumps(result))
    assert not sweep.is_evaluated(run, settings)  # the recipe now draws 16, not 256


def test_status_says_where_each_run_stands_and_the_hours_left(tmp_path):
    from rgcrl_trl.sweep.status import RECENT_S, format_status, sweep_status
    settings = EvalSettings(budget_scales=(1.0,))
    now = 1_000_000.0
    done, stopped, training, fresh, other = (Run(m, "Reach", s, tmp_path) for m, s in (
        ("td3_her", 0), ("td3_her", 1), ("td3_her", 2), ("td3_her", 3), ("rgcrl", 0)))
    fake_training(done)
    fake_eval(done, settings, [1.0], [0.1])
    for run, steps, age in ((stopped, 5000, RECENT_S + 1), (training, 10000, 5)):
        run.dir.mkdir(parents=True)
        progress = run.dir / "progress.json"
        progress.write_text(json.dumps({"curve": [
            {"epoch": 1, "env_steps": steps, "time/elapsed_s": steps / 50}]}))  # 50 steps/s
        os.utime(progress, (now - age, now - age))
    (stopped.dir / "state.pt").write_bytes(b"")
    rows = sweep_status([done, stopped, training, fresh, other], settings,
                        ["collector.epochs=4"], now=now)
    total = 4 * 50 * 50  # epochs x episodes per epoch x episode steps
    assert [(r["state"], r["env_steps"], r["total"]) for r in rows] == [
        ("evaluated", total, total), ("stopped, resumable (state.pt)", 5000, total),
        ("training", 10000, total), ("not started", 0, total), ("not started", 0, total)]
    assert rows[1]["hours_left"] == pytest.approx((total - 5000) / 50 / 3600)
    assert rows[3]["estimated"] and rows[3]["hours_left"] == pytest.approx(total / 50 / 3600)
    assert rows[4]["hours_left"] is None  # no rgcrl run has a speed to go by
    text = format_status(rows)
    assert "| td3_her_Reach_s3 | not started | 0 / 10,000 | ~50.0 | ~0.1 |" in text
    assert "1 run(s) without any speed to go by" in text


def test_status_speed_is_the_recent_one_not_the_life_average():
    from rgcrl_trl.sweep.status import recent_speed
    # 10 slow epochs (25 steps/s, a third job beside it), then 30 at 50 steps/s
    curve, steps, elapsed = [], 0, 0.0
    for epoch in range(1, 41):
        steps += 2500
        elapsed += 2500 / (25 if epoch <= 10 else 50)
        curve.append({"epoch": epoch, "env_steps": steps, "time/elapsed_s": elapsed})
    assert recent_speed(curve) == pytest.approx(50.0)
    # a window as long as the curve: from the end of its first epoch
    assert recent_speed(curve, epochs=40) == pytest.approx(39 * 2500 / (elapsed - 100))
    assert recent_speed(curve[:1]) == pytest.approx(25.0)
    assert recent_speed([]) is None


def test_eval_command_falls_back_to_the_recipe_budget_for_old_checkpoints(tmp_path):
    settings = EvalSettings(episodes=5, budget_scales=(0.0, 1.0, 2.0), budget_episodes=2,
                            attack_from="checkpoint")
    run = Run("sac_her", "Reach", 2, tmp_path)
    fake_training(run)
    cmd = planning._eval_command(run, settings)
    assert cmd[1:3] == ["-m", "rgcrl_trl.evaluate"]
    assert cmd[cmd.index("--seed") + 1] == str(sweep.DEFAULT_EVAL_SEED + 2)
    assert cmd[cmd.index("--budget-scales") + 1] == "0,1,2"
    assert "--attack-config" not in cmd
    run.summary.write_text(json.dumps({"config": {"env": {}}}))  # saved before `attack`
    cmd = planning._eval_command(run, settings)
    assert cmd[cmd.index("--attack-config") + 1].endswith("recipes/config_sac_her.yaml")


@pytest.mark.slow
def test_report_markdown_csv_and_figures(tmp_path):
    settings = EvalSettings(budget_scales=(0.0, 1.0, 2.0))
    runs = []
    for method, succ, rob in (("td3_her", [1.0, 0.0], [0.1, 0.3]),
                              ("rgcrl", [1.0, 1.0], [0.01, 0.03])):
        for seed in (0, 1):
            run = Run(method, "Reach", seed, tmp_path / "runs")
            fake_training(run, curve=((1, 0.2 + 0.2 * seed), (2, 0.9)))
            fake_eval(run, settings, succ, rob, budget={0.0: ([1.0], [0.0]),
                                                        2.0: ([0.0], [0.6])})
            runs.append(run)
    paths = sweep.write_report(runs, tmp_path / "report")
    md = paths["table2.md"].read_text()
    assert "| Task | Metric | TD3-HER | RGCRL |" in md
    assert "| Reach | Success Rate | 0.500 ± 0.500 (0.995 ± 0.071) | 1.000 ± 0.000 (1.000 ± " \
           "0.000) |" in md
    assert "|  | Robustness | 0.200 ± 0.100 (0.095 ± 0.058) | 0.020 ± 0.010 (0.003 ± 0.002) |" \
           in md
    assert "| Reach | TD3-HER | 2 (0 1) | 4 | 1.000 ± 0.000 |" in md
    assert "| Reach | TD3-HER | 0 1 | 1 / 1 (0.000) | 0.5 / 0.5 (0.000) | 0.2 / 0.2 (0.000) |" in md
    rows = list(csv.DictReader(paths["table2.csv"].open()))
    assert [(r["method"], r["seeds"], r["episodes"]) for r in rows] == [
        ("td3_her", "2", "4"), ("rgcrl", "2", "4")]
    assert float(rows[0]["robustness_std"]) == pytest.approx(0.1)
    assert float(rows[1]["paper_robustness"]) == 0.003
    budget = list(csv.DictReader(paths["budget.csv"].open()))
    assert [(r["method"], float(r["scale"])) for r in budget] == [
        (m, s) for m in ("td3_her", "rgcrl") for s in (0.0, 1.0, 2.0)]
    assert [float(r["robustness"]) for r in budget] == pytest.approx([0, 0.2, 0.6, 0, 0.02, 0.6])
    assert [float(r["success"]) for r in budget] == pytest.approx([1, 0.5, 0, 1, 1, 0])
    for name in ("fig3_training_curves.png", "fig5_success.png", "fig6_robustness.png",
                 "budget_sweep.png"):
        data = paths[name].read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name


def test_figure_legends_count_each_methods_seeds():
    """A pool with fewer seeds (or a collapsed one among them) must be visible in the legend,
    also for rows read back from a CSV, where the counts are strings."""
    from rgcrl_trl.sweep.figures import method_label
    assert method_label("td3_her", [{"seeds": 3}, {"seeds": 2}]) == "TD3-HER (3 seeds)"
    assert method_label("rgcrl", [{"seeds": "1"}]) == "RGCRL (1 seed)"
    assert method_label("sac_her", [{"scale": 1.0}]) == "SAC-HER"


def _report(tmp_path, task, methods, name):
    """A task's report folder from fake runs (2 seeds per method)."""
    settings = EvalSettings(budget_scales=(0.0, 1.0))
    runs = []
    for method, succ, rob in methods:
        for seed in (0, 1):
            run = Run(method, task, seed, tmp_path / f"runs_{name}")
            fake_training(run, curve=((1, 0.1 * seed), (2, 0.5)))
            fake_eval(run, settings, succ, rob)
            runs.append(run)
    return sweep.write_report(runs, tmp_path / name)


@pytest.mark.slow
def test_merge_puts_the_reports_of_tasks_run_apart_side_by_side(tmp_path, capsys):
    reach = _report(tmp_path, "Reach", [("td3_her", [1.0, 1.0], [0.1, 0.1])], "reach")
    push = _report(tmp_path, "Push", [("td3_her", [1.0, 0.0], [0.4, 0.2]),
                                      ("rgcrl", [1.0, 1.0], [0.05, 0.03])], "push")
    old = [{k: v for k, v in r.items()  # a report made before these columns
            if k != "attack" and "by_seed" not in k and "seed_std" not in k}
           for r in sweep.read_csv(reach["table2.csv"])]
    sweep.write_csv(old, reach["table2.csv"])
    out = tmp_path / "table2"
    assert sweep.main(["--merge", f"{reach['table2.csv'].parent},{push['table2.csv'].parent}",
                       "--report-dir", str(out)]) == 0
    rows = sweep.read_csv(out / "table2.csv")
    assert [(r["task"], r["method"], r["attack"], r["seeds"], r["seed_list"]) for r in rows] == [
        ("Reach", "td3_her", "mixed", 2, "0 1"), ("Push", "td3_her", "mixed", 2, "0 1"),
        ("Push", "rgcrl", "mixed", 2, "0 1")]
    # each task's rows are its own report's, not pooled again
    assert rows[1]["success"] == pytest.approx(0.5) and rows[1]["robustness"] == pytest.approx(0.3)
    assert rows[1] == sweep.read_csv(push["table2.csv"])[0]
    md = (out / "table2.md").read_text()
    assert "| Reach | Success Rate | 1.000 ± 0.000 (0.995 ± 0.071) |  |" in md
    assert "| Push | Success Rate | 0.500 ± 0.500 (0.845 ± 0.362) | 1.000 ± 0.000 (0.990" in md
    assert "| Reach | TD3-HER | 0 1 | n/a | n/a | n/a |" in md
    assert "n/a: the Reach rows come from a report made before the per-seed columns" in md
    assert "n/a" not in push["table2.md"].read_text()  # a report of today has every column
    assert "| Push | RGCRL | 0 1 | 1 / 1 (0.000) | 1 / 1 (0.000) | 0.04 / 0.04 (0.000) |" in md
    curves = sweep.read_csv(out / "curves.csv")
    assert {(r["task"], r["method"]) for r in curves} == {("Reach", "td3_her"),
                                                           ("Push", "td3_her"), ("Push", "rgcrl")}
    assert [r["success"] for r in curves if r["epoch"] == 1] == pytest.approx([0.05] * 3)
    assert len(sweep.read_csv(out / "budget.csv")) == 6  # 3 (task, method) x scales 0, 1
    for name in ("fig3_training_curves.png", "fig5_success.png", "fig6_robustness.png",
                 "budget_sweep.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert "merged report" in capsys.readouterr().out


def test_merge_refuses_what_it_cannot_combine_exactly(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    for folder in (a, b):
        folder.mkdir()
        sweep.write_csv([{"task": "Push", "method": "rgcrl", "attack": "mixed", "seeds": 1,
                          "seed_list": "0", "success": 1.0}], folder / "table2.csv")
    with pytest.raises(ValueError, match=r"rgcrl on Push is in both .*a and .*b"):
        sweep.merge_reports([a, b], tmp_path / "out")
    with pytest.raises(ValueError, match=r"tested under 'mixed', not 'strongest'"):
        sweep.merge_reports([a], tmp_path / "out", attack="strongest")
    with pytest.raises(ValueError, match=r"has no table2.csv"):
        sweep.merge_reports([tmp_path / "missing"], tmp_path / "out")
    (b / "table2.csv").write_text("x,y\n1,2\n")
    with pytest.raises(ValueError, match=r"no task / method column"):
        sweep.merge_reports([b], tmp_path / "out")
    with pytest.raises(SystemExit):  # --merge without the folder to write
        sweep.main(["--merge", str(a)])
    assert not (tmp_path / "out").exists()


def test_ray_path_submits_every_step_as_a_one_cpu_task(tmp_path, monkeypatch):
    """A fake ``ray`` module records the calls; the eval task gets the train task's ref."""
    log = []

    class Ref:
        def __init__(self, value):
            self.value = value

    class Remote:
        def __init__(self, fn, opts):
            self.fn, self.opts = fn, opts

        def remote(self, *args):
            ref = Ref(self.fn(*[a.value if isinstance(a, Ref) else a for a in args]))
            log.append(("remote", self.opts, args, ref))
            return ref

    fake = types.ModuleType("ray")
    fake.init = lambda **kw: log.append(("init", kw))
    fake.remote = lambda **opts: (lambda fn: Remote(fn, opts))
    fake.get = lambda refs: [r.value for r in refs]
    fake.shutdown = lambda: log.append(("shutdown",))
    monkeypatch.setitem(sys.modules, "ray", fake)

    settings = EvalSettings(episodes=2, budget_scales=(1.0,))
    runs = [Run("td3_her", "Reach", s, tmp_path) for s in (0, 1)]
    fake_training(runs[1])
    runner = FakeRunner(settings)
    runner.runs = runs
    monkeypatch.setattr(execute, "run_command", runner)
    jobs, _ = sweep.plan(runs, settings)
    status = sweep.execute_ray(jobs, settings, "ray://head:10001")
    assert log[0] == ("init", {"address": "ray://head:10001"})
    remotes = [entry for entry in log if entry[0] == "remote"]
    assert len(remotes) == 3 and all(opts == {"num_cpus": 1} for _, opts, _, _ in remotes)
    (_, _, train_args, train_ref), (_, _, eval_args, _), (_, _, eval1_args, _) = remotes
    assert "env.seed=0" in train_args[0] and train_args[2] == 0
    assert "rgcrl_trl.evaluate" in eval_args[0] and eval_args[2] is train_ref  # after train
    assert "rgcrl_trl.evaluate" in eval1_args[0] and eval1_args[2] == 0
    assert status == {"td3_her_Reach_s0.train": 0, "td3_her_Reach_s0.eval": 0,
                      "td3_her_Reach_s1.eval": 0}
    assert runs[0].eval_json("mixed").is_file() and log[-1] == ("shutdown",)
    log.clear()
    sweep.execute_ray([], settings, "local", workers=2)
    assert log == [("init", {"num_cpus": 2}), ("shutdown",)]


def test_ray_missing_is_a_clear_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(ImportError, match=r"pip install -e '\.\[ray\]'"):
        sweep.execute_ray([], EvalSettings(), "local")


def test_cli_rejects_bad_arguments(capsys):
    for args, msg in ((["--methods", "td3_her,ppo"], "unknown method 'ppo'"),
                      (["--tasks", "Fly"], "unknown task 'Fly'"),
                      (["--seeds", "0,x"], "seed 'x' is not an integer"),
                      (["--budget-scales", "-1"], "budget scale '-1' must be"),
                      (["--workers", "0"], "--workers must be a positive integer"),
                      (["env.task=Push"], "sets 'env.task'")):
        with pytest.raises(SystemExit):
            sweep.main(args)
        assert msg in capsys.readouterr().err


def test_run_command_logs_and_stops_after_a_failed_step(tmp_path):
    log = tmp_path / "logs" / "x.log"
    assert sweep.run_command([sys.executable, "-c", "print('hello'); raise SystemExit(3)"],
                             str(log)) == 3
    assert "hello" in log.read_text() and log.read_text().startswith("$ ")
    assert sweep.run_command([sys.executable, "-c", "print('never')"], str(log), after=3) == 3
    assert "never" not in log.read_text()


@pytest.mark.slow
def test_tiny_real_sweep_trains_evaluates_reports_and_skips_on_rerun(tmp_path, monkeypatch):
    """One real tiny recipe run and its real evaluation, through the CLI and the commands the
    sweep builds (run in this process); the rerun runs no command at all."""
    from rgcrl_trl import evaluate
    from test_recipes import load_module

    def run_in_process(cmd, log, after=0):
        if "rgcrl_trl.evaluate" in cmd:
            evaluate.main(cmd[3:])
        else:
            load_module(cmd[1]).main(cmd[2:])
        return 0

    monkeypatch.setattr(execute, "run_command", run_in_process)
    args = ["--methods", "td3_her", "--tasks", "Reach", "--seeds", "0", "--out",
            str(tmp_path / "runs"), "--episodes", "2", "--budget-scales", "0,1",
            "--budget-episodes", "1", "--report-dir", str(tmp_path / "report"), *TINY]
    assert sweep.main(args) == 0
    run = Run("td3_her", "Reach", 0, tmp_path / "runs")
    summary = json.loads(run.summary.read_text())
    assert summary["env_steps"] == 2 * 2 * 50 and summary["config"]["env"]["seed"] == 0
    result = json.loads(run.eval_json("mixed").read_text())
    assert [r["scale"] for r in result["attacked"]] == [0.0, 1.0]
    assert result["attacked"][0]["robustness"] == 0.0
    assert result["attack_source"].endswith("recipes/config_td3_her.yaml")  # the recipe's now
    assert result["attack_config"] == sweep.recipe_attack_section("td3_her")
    assert result["seed"] == sweep.DEFAULT_EVAL_SEED
    rows = list(csv.DictReader((tmp_path / "report" / "table2.csv").open()))
    assert len(rows) == 1 and rows[0]["episodes"] == "2" and rows[0]["seeds"] == "1"
    assert (tmp_path / "report" / "fig3_training_curves.png").is_file()

    calls = []
    monkeypatch.setattr(execute, "run_command", lambda *a: calls.append(a) or 0)
    assert sweep.main(args) == 0
    assert calls == []

    # --export releases the evaluated run: a small policy file that loads, and the index
    from rgcrl_trl.evaluate import load_policy
    models = tmp_path / "models"
    assert sweep.main([*args, "--export", str(models)]) == 0
    released = models / "Reach" / "td3_her_s0.pt"
    import torch
    meta = torch.load(released, weights_only=True)
    assert meta["kind"] == "policy" and meta["commit"] == summary["commit"]
    assert meta["env_steps"] == 200 and meta["seed"] == 0
    assert meta["evaluation"]["clean_success"] == result["clean"]["success_rate"]
    assert meta["evaluation"]["robustness"] == result["attacked"][1]["robustness"]
    assert "critic" not in meta and "optim" not in str(sorted(meta))
    actor, _, _ = load_policy(released)
    assert "| `Reach/td3_her_s0.pt` |" in (models / "README.md").read_text()
    before = released.stat().st_mtime_ns
    assert sweep.main([*args, "--export", str(models)]) == 0   # up to date: not rewritten
    assert released.stat().st_mtime_ns == before


def test_restore_portable_refuses_a_file_that_is_not_a_state(tmp_path, capsys):
    """A DIR/<run>.pt that is not a state.pt is named and nothing is copied; a grid with no
    portable state says so."""
    import torch

    carry = tmp_path / "carry"
    carry.mkdir()
    torch.save({"format": 1, "config": {}}, carry / "td3_her_Reach_s0.pt")  # a checkpoint
    grid = ["--methods", "td3_her", "--tasks", "Reach", "--seeds", "0,1",
            "--out", str(tmp_path / "runs")]
    with pytest.raises(SystemExit) as exit_info:
        sweep.main([*grid, "--restore-portable", str(carry)])
    assert exit_info.value.code == 2
    assert "td3_her_Reach_s0.pt' is not an rgcrl-trl state" in capsys.readouterr().err
    assert not (tmp_path / "runs" / "td3_her_Reach_s0" / "state.pt").exists()
    assert sweep.main([*grid, "--save-portable", str(carry)]) == 0
    assert "no run of the grid to carry" in capsys.readouterr().out


def test_a_training_stopped_by_a_signal_is_reported_as_resumable_not_failed(
        tmp_path, monkeypatch, capsys):
    """The recipe's exit 3 (stopped, state.pt written) is no failure: the sweep names the run
    as resumable and exits 3 too; any other non-zero exit is still a failure (exit 1)."""
    args = ["--methods", "td3_her", "--tasks", "Reach", "--seeds", "0,1", "--out",
            str(tmp_path / "runs"), "--report-dir", str(tmp_path / "report")]
    monkeypatch.setattr(execute, "run_command", lambda cmd, log, after=0: 3)
    assert sweep.main(args) == 3
    captured = capsys.readouterr()
    assert ("stopped by a signal, resumable with the same command (state.pt written): "
            "td3_her_Reach_s0, td3_her_Reach_s1") in captured.out
    assert "failed steps" not in captured.err
    codes = iter([3, 1])
    monkeypatch.setattr(execute, "run_command", lambda cmd, log, after=0: next(codes))
    assert sweep.main(args) == 1
    captured = capsys.readouterr()
    assert "resumable with the same command (state.pt written): td3_her_Reach_s0\n" in captured.out
    assert "failed steps (see their logs): {'td3_her_Reach_s1.train': 1" in captured.err


@pytest.mark.slow
def test_records_keep_finished_runs_through_a_machine_replacement(tmp_path, capsys):
    """``--records``: finished runs keep their summary and eval JSON in DIR; with the run
    directories gone they are reported from there (the same pooled rows), never trained
    again, counted as done by --status; a record evaluated otherwise drops its run."""
    import shutil

    from rgcrl_trl.sweep.records import save_records, with_records
    from rgcrl_trl.sweep.release import export_runs
    from rgcrl_trl.sweep.status import sweep_status

    settings = EvalSettings(episodes=2, budget_scales=(0.0, 1.0))
    out, records = tmp_path / "runs", tmp_path / "records"
    runs = [Run("td3_her", "Reach", s, out) for s in (0, 1, 2)]
    for run, successes in zip(runs[:2], ([1.0, 0.0], [0.0, 0.0])):
        fake_training(run)
        fake_eval(run, settings, successes, [0.1, 0.3])
    before = sweep.table2_rows(sweep.collect(runs))
    notes = save_records(runs, settings, records)
    assert [n.split(":")[0] for n in notes] == ["td3_her_Reach_s0", "td3_her_Reach_s1"]
    for run in runs[:2]:
        for name in ("summary.json", "eval_mixed.json"):
            assert (records / run.name / name).read_bytes() == (run.dir / name).read_bytes()
    assert save_records(runs, settings, records) == []   # unchanged: nothing rewritten
    assert not (records / runs[2].name).exists()          # not finished: no record

    shutil.rmtree(out)                                    # the machine is replaced
    kept, notes = with_records(runs, settings, records)
    assert [r.record for r in kept] == [True, True, False] and len(notes) == 2
    assert sweep.table2_rows(sweep.collect(kept)) == before
    jobs, notes = sweep.plan(kept, settings)
    assert [j.run.name for j in jobs] == ["td3_her_Reach_s2"]   # only the unfinished run trains
    assert notes[0] == f"td3_her_Reach_s0: finished and evaluated (record in {records}), skipped"
    rows = sweep_status(kept, settings, ["collector.epochs=4"])
    assert [r["state"] for r in rows[:2]] == [f"evaluated (record in {records})"] * 2
    assert rows[0]["env_steps"] == rows[0]["total"] == 4 * 50 * 50
    export = export_runs(kept, settings, tmp_path / "models")
    assert "not exported" in export[0] and not (tmp_path / "models" / "Reach").exists()

    # a record made under other settings is neither reported nor a reason to retrain
    other = EvalSettings(episodes=3, budget_scales=(0.0, 1.0))
    kept, notes = with_records(runs, other, records)
    assert [r.name for r in kept] == ["td3_her_Reach_s2"]
    assert "was evaluated with other settings" in notes[0]
    # a run finished in --out again is taken from there, and its record updated
    fake_training(runs[0])
    fake_eval(runs[0], settings, [1.0, 1.0], [0.2, 0.2])
    kept, _ = with_records(runs, settings, records)
    assert kept[0] == runs[0] and not kept[0].record
    assert save_records(kept, settings, records)[0].startswith("td3_her_Reach_s0: record")

    grid = ["--methods", "td3_her", "--tasks", "Reach", "--seeds", "0,1,2", "--out", str(out),
            "--episodes", "2", "--budget-scales", "0,1", "--records", str(records)]
    assert sweep.main([*grid, "--status"]) == 0
    text = capsys.readouterr().out
    assert f"| td3_her_Reach_s1 | evaluated (record in {records}) |" in text
    assert "| td3_her_Reach_s0 | evaluated |" in text


@pytest.mark.slow
def test_policies_evaluates_released_files_and_trains_nothing(tmp_path, monkeypatch, capsys):
    """``--policies DIR``: each DIR/<task>/<method>_s<seed>.pt is evaluated (the eval
    command names the file, never a run checkpoint), a missing file is skipped with a note,
    nothing is trained, the report pools the files' evaluations; what only a training run has
    (overrides, --export, --records, --status) is refused."""
    settings = EvalSettings(episodes=2, budget_scales=(0.0, 1.0))
    models, out = tmp_path / "models", tmp_path / "runs"
    (models / "Reach").mkdir(parents=True)
    for seed in (0, 2):
        (models / "Reach" / f"td3_her_s{seed}.pt").write_bytes(b"")
    runs = [Run("td3_her", "Reach", s, out, policy=models / "Reach" / f"td3_her_s{s}.pt")
            for s in (0, 1, 2)]
    runner = FakeRunner(settings)
    runner.runs = runs
    monkeypatch.setattr(execute, "run_command", runner)
    grid = ["--methods", "td3_her", "--tasks", "Reach", "--seeds", "0,1,2", "--out", str(out),
            "--episodes", "2", "--budget-scales", "0,1", "--report-dir", str(tmp_path / "rep")]
    assert sweep.main([*grid, "--policies", str(models)]) == 0
    text = capsys.readouterr().out
    assert f"td3_her_Reach_s1: no released policy {models / 'Reach' / 'td3_her_s1.pt'}" in text
    assert len(runner.calls) == 2 and all("rgcrl_trl.evaluate" in c for c in runner.calls)
    assert [c[3] for c in runner.calls] == [str(runs[0].checkpoint.resolve()),
                                            str(runs[2].checkpoint.resolve())]
    assert not (out / "td3_her_Reach_s0" / "checkpoint.pt").exists()
    assert (out / "td3_her_Reach_s0" / "eval_mixed.json").is_file()
    rows = list(csv.DictReader((tmp_path / "rep" / "table2.csv").open()))
    assert rows[0]["seed_list"] == "0 2" and rows[0]["success_by_seed"] == "0.5 0.5"
    assert not (tmp_path / "rep" / "fig3_training_curves.png").exists()
    runner.calls.clear()
    assert sweep.main([*grid, "--policies", str(models)]) == 0   # evaluated: nothing to run
    assert runner.calls == []
    capsys.readouterr()
    for extra, msg in ((["--export", str(tmp_path / "m2")], "--export does not apply"),
                       (["--records", str(tmp_path / "r")], "--records does not apply"),
                       (["--status"], "--status does not apply"),
                       (["collector.epochs=3"], "trains nothing"),
                       (["--policies", str(tmp_path / "none")], "is not a folder")):
        policies = [] if "--policies" in extra else ["--policies", str(models)]
        with pytest.raises(SystemExit):
            sweep.main([*grid, *policies, *extra])
        assert msg in capsys.readouterr().err


def test_a_runs_record_is_kept_as_soon_as_it_is_evaluated(tmp_path, capsys, monkeypatch):
    """With --records, a sweep stopped after its first run (here: the second run's training
    raises, as a sweep killed mid-run never reaches its end) has already kept that run's record."""
    settings = EvalSettings(episodes=2, budget_scales=(1.0,))
    out, records = tmp_path / "runs", tmp_path / "records"
    runs = [Run("td3_her", "Reach", s, out) for s in (0, 1)]
    runner = FakeRunner(settings)
    runner.runs = runs

    def stopped_at_the_second_run(cmd, log, after=0):
        if "logger.exp_name=td3_her_Reach_s1" in cmd:
            raise KeyboardInterrupt
        return runner(cmd, log, after)

    argv = ["--methods", "td3_her", "--tasks", "Reach", "--seeds", "0,1", "--out", str(out),
            "--episodes", "2", "--budget-scales", "1", "--records", str(records)]
    monkeypatch.setattr("rgcrl_trl.sweep.execute.run_command", stopped_at_the_second_run)
    with pytest.raises(KeyboardInterrupt):
        sweep.main(argv)
    assert (records / "td3_her_Reach_s0" / "eval_mixed.json").read_bytes() == \
        runs[0].eval_json("mixed").read_bytes()
    assert not (records / "td3_her_Reach_s1").exists()
    assert "td3_her_Reach_s0: record" in capsys.readouterr().out
