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
