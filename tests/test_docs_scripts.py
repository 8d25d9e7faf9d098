"""The analysis scripts (sota-check/flips.py, released_compare.py) that turn committed records
into the tables of docs/results.md."""
import json
from pathlib import Path

import pytest

from test_recipes import load_module

ROOT = Path(__file__).resolve().parents[1]


def script(relpath):
    return load_module(ROOT / relpath)


def test_sign_test_is_the_exact_two_sided_binomial():
    flips = script("sota-check/flips.py")
    assert flips.sign_test(0, 0) == 1.0
    assert flips.sign_test(5, 0) == pytest.approx(2 / 32)       # 2 * 0.5 ** 5
    assert flips.sign_test(16, 10) == pytest.approx(0.3269, abs=1e-4)  # scipy.stats.binomtest
    assert flips.sign_test(10, 16) == flips.sign_test(16, 10)
    assert flips.sign_test(3, 3) == 1.0                          # capped, not 2 * P(X >= 3)


def _record(root, run, clean, attacked, scale=1.0):
    d = root / run
    d.mkdir(parents=True)
    (d / "eval_mixed.json").write_text(json.dumps(
        {"clean": {"successes": clean},
         "attacked": [{"scale": 0.0, "successes": clean},
                      {"scale": scale, "successes": attacked}]}))


def test_flips_counts_each_episode_pair_and_pools_per_method(tmp_path, capsys):
    flips = script("sota-check/flips.py")
    _record(tmp_path, "rgcrl_Push_s0", [1, 1, 0, 1], [0, 1, 1, 0])   # lost 2, gained 1
    _record(tmp_path, "rgcrl_Push_s1", [1, 0], [0, 0])               # lost 1
    _record(tmp_path, "td3_her_Push_s0", [0, 1], [0, 1])             # none
    flips.main(["--records", str(tmp_path)])
    rows = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:6]]
            for line in capsys.readouterr().out.splitlines()[2:]}
    assert rows["rgcrl_Push_s0"] == ["4", "2", "1", "1.00"]
    assert rows["**rgcrl, pooled**"] == ["6", "3", "1", f"{flips.sign_test(3, 1):.2f}"]
    assert rows["**td3_her, pooled**"] == ["2", "0", "0", "1.00"]


def test_flips_rejects_a_record_without_the_budget_row(tmp_path):
    flips = script("sota-check/flips.py")
    _record(tmp_path, "rgcrl_Push_s0", [1, 0], [1, 0], scale=2.0)
    with pytest.raises(SystemExit, match="no attacked test at the budget"):
        flips.main(["--records", str(tmp_path)])
    with pytest.raises(SystemExit, match="no .*_Reach_s"):
        flips.main(["--records", str(tmp_path), "--task", "Reach"])


def _eval_json(clean, attacked, f):
    rate = lambda xs: sum(xs) / len(xs)  # noqa: E731
    return {"episodes": len(clean), "seed": 123456, "attack": "mixed",
            "clean": {"successes": clean, "success_rate": rate(clean)},
            "attacked": [{"scale": 1.0, "successes": attacked, "success_rate": rate(attacked),
                          "robustness_per_episode": f, "robustness": rate(f)}]}


def test_released_compare_reports_figures_and_changed_episodes(tmp_path, capsys):
    """sota-check/released_compare.py: released figures (the file's metadata) against the
    re-evaluation, and the episodes that changed against the run's record."""
    import torch

    compare = script("sota-check/released_compare.py")
    runs, models, records = tmp_path / "runs", tmp_path / "models", tmp_path / "records"
    record = _eval_json([1, 1, 0, 1], [1, 0, 0, 1], [0.1, 0.2, 0.3, 0.4])
    now = _eval_json([1, 1, 1, 1], [1, 0, 0, 0], [0.1, 0.2, 0.3, 0.5])
    for root, result in ((runs, now), (records, record)):
        (root / "rgcrl_Push_s0").mkdir(parents=True)
        (root / "rgcrl_Push_s0" / "eval_mixed.json").write_text(json.dumps(result))
    (models / "Push").mkdir(parents=True)
    meta = {"commit": "abc1234", "evaluation": compare.policy_summary(record)}
    torch.save(meta, models / "Push" / "rgcrl_s0.pt")
    argv = ["--runs", str(runs), "--models", str(models), "--records", str(records)]
    compare.main(argv)
    row = capsys.readouterr().out.splitlines()[2]
    cells = [c.strip() for c in row.split("|")[1:-1]]
    assert cells == ["Push/rgcrl_s0", "`abc1234`", "0.75 / 1.00", "0.50 / 0.25",
                     "0.2500 / 0.2750", "1, 1", "no"]
    (models / "Push" / "rgcrl_s0.pt").unlink()
    with pytest.raises(SystemExit, match="no released policy .*rgcrl_s0.pt"):
        compare.main(argv)


def _curve(successes, every=2, first_steps=5000):
    """A curve with a test every ``every`` epochs of 2500 env steps."""
    return [{"epoch": every * (i + 1), "env_steps": first_steps * (i + 1), "eval/success_rate": s}
            for i, s in enumerate(successes)]


def test_curve_marks_means_end_at_the_last_test_within_the_mark():
    marks = script("sota-check/curve_marks.py")
    curve = _curve([0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7])   # tests at 5 k ... 40 k
    # the window of 10 epochs ending at 25 k holds the tests at 5-25 k; at 27 k the same
    assert marks.mean_at(curve, 25_000, 10) == pytest.approx(0.2)
    assert marks.mean_at(curve, 27_000, 10) == pytest.approx(0.2)
    assert marks.mean_at(curve, 40_000, 4) == pytest.approx(0.65)   # the last two tests
    assert marks.mean_at(curve, 45_000, 10) is None                  # past the curve's end
    assert marks.mean_at(curve, 4_000, 10) is None                   # before its first test


def test_curve_marks_pass_needs_a_full_window():
    marks = script("sota-check/curve_marks.py")
    # one perfect test first: a window that is not yet 10 epochs long does not count
    curve = _curve([1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 0.9, 1.0])
    assert marks.passes_from(curve, 0.95, 10) == 35_000   # the tests at 15-35 k: mean 1.0
    assert marks.passes_from(curve, 1.01, 10) is None
    # a test every epoch: the first full window is the tenth test
    every_epoch = [{"epoch": i + 1, "env_steps": 2500 * (i + 1), "eval/success_rate": 1.0}
                   for i in range(12)]
    assert marks.passes_from(every_epoch, 0.95, 10) == 25_000


def test_curve_marks_prints_the_doc_row_and_refuses_bad_input(tmp_path, capsys):
    marks = script("sota-check/curve_marks.py")
    path = tmp_path / "progress.json"
    path.write_text(json.dumps({"curve": _curve([0.5] * 4 + [1.0] * 6)}))
    marks.main([str(path), "--at", "20k,50k,60k"])
    out = capsys.readouterr().out.splitlines()
    assert out == ["10-epoch clean mean at 20 k / 50 k / 60 k: 0.50 / 1.00 / -",
                   "10-epoch clean mean >= 0.95 from: 45 k (curve to 50 k)"]
    with pytest.raises(SystemExit):
        marks.main([str(path), "--at", "20k,lots"])
    assert "not an env-step count: 'lots'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        marks.main([str(path), "--threshold", "95"])
    assert "--threshold must be in [0, 1], got 95.0" in capsys.readouterr().err
    path.write_text(json.dumps({"curve": _curve([0.5, 0.5])[::-1]}))
    with pytest.raises(SystemExit, match="epochs are not increasing"):
        marks.main([str(path)])


def test_f_by_goal_resets_alone_give_the_goals_of_played_episodes():
    """sota-check/f_by_goal.py recomputes a test's goal heights from resets of a fresh env; the
    test env plays its episodes between those resets, so stepping must not change the goals."""
    from rgcrl_trl.envs import make_env

    by_goal = script("sota-check/f_by_goal.py")
    env = make_env("PickAndPlace", seed=11, max_episode_steps=6)
    played = []
    for _ in range(3):
        td = env.rollout(6)                        # random actions, a whole episode
        played.append(float(td["desired_goal"][0, 2] - td["achieved_goal"][0, 2]))
    env.close()
    assert by_goal.goal_heights("PickAndPlace", 11, 3) == pytest.approx(played, abs=1e-7)
    assert by_goal.goal_heights("PickAndPlace", 12, 3) != pytest.approx(played, abs=1e-7)


def test_f_by_goal_splits_success_and_f_by_goal_height():
    by_goal = script("sota-check/f_by_goal.py")
    heights = [0.0, 0.02, 0.1, 0.15, 0.0]          # table, low air, high air, high air, table
    bins = by_goal.split_by_goal(heights, [1, 1, 0, 1, 1], [0.1, 0.2, 0.01, 0.03, 0.3])
    assert bins["table"] == {"episodes": 2, "success": 1.0, "f": pytest.approx(0.2)}
    assert bins["low air"] == {"episodes": 1, "success": 1.0, "f": pytest.approx(0.2)}
    assert bins["high air"] == {"episodes": 2, "success": 0.5, "f": pytest.approx(0.02)}
    assert bins["all"] == {"episodes": 5, "success": 0.8, "f": pytest.approx(0.128)}
    assert by_goal.split_by_goal([0.1], [1], [0.5])["table"] == {
        "episodes": 0, "success": None, "f": None}
    with pytest.raises(ValueError, match="lengths 2, 1, 2"):
        by_goal.split_by_goal([0.0, 0.1], [1], [0.1, 0.2])


def test_f_by_goal_prints_a_row_per_record_and_refuses_other_tasks(tmp_path, capsys, monkeypatch):
    by_goal = script("sota-check/f_by_goal.py")
    monkeypatch.setattr(by_goal, "goal_heights", lambda task, seed, n: [0.0, 0.1, 0.2][:n])
    result = {**_eval_json([1, 1, 0], [1, 0, 0], [0.04, 0.01, 0.02]), "task": "PickAndPlace"}
    (tmp_path / "td3_her_PickAndPlace_s2").mkdir()
    (tmp_path / "td3_her_PickAndPlace_s2" / "eval_mixed.json").write_text(json.dumps(result))
    by_goal.main(["--records", str(tmp_path), "--json", str(tmp_path / "rows.json")])
    row = capsys.readouterr().out.splitlines()[2]
    assert [c.strip() for c in row.split("|")[1:-1]] == [
        "td3_her_PickAndPlace_s2", "123456", "1.00 / 0.0400 (1)", "-", "0.00 / 0.0150 (2)",
        "0.33 / 0.0233"]
    assert json.loads((tmp_path / "rows.json").read_text())[0]["bins"]["high air"]["episodes"] == 2
    result["task"] = "Push"
    (tmp_path / "td3_her_PickAndPlace_s2" / "eval_mixed.json").write_text(json.dumps(result))
    with pytest.raises(SystemExit, match="a record of task 'Push'"):
        by_goal.main(["--records", str(tmp_path)])
    with pytest.raises(SystemExit, match="no .*eval_strongest.json"):
        by_goal.main(["--records", str(tmp_path), "--attack", "strongest"])
