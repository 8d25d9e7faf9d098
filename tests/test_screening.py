"""sota-check/screening.py: the per-run summary of the tuned-protocol screening."""
import importlib.util
import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _screening():
    spec = importlib.util.spec_from_file_location("screening", ROOT / "sota-check" / "screening.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _curve():
    rows = []
    for epoch in range(1, 6):
        rows.append({"epoch": epoch, "env_steps": 2500 * epoch, "eval/success_rate": 0.1 * epoch,
                     "eval_attacked/success_rate": 0.05 * epoch,
                     "eval_attacked/robustness": 0.01 * epoch, "train/lambda": 1.0 / epoch,
                     "time/elapsed_s": 50.0 * epoch, "time/train_env_steps_per_s": 50.0})
    rows.append({"epoch": 6, "env_steps": 15000})   # an epoch without evaluation is skipped
    return rows


def test_curve_summary_averages_the_last_evaluated_epochs():
    s = _screening().curve_summary(_curve(), last=2)
    assert s["epoch"] == 5 and s["env_steps"] == 12500 and s["epochs_averaged"] == 2
    assert s["clean"] == pytest.approx((0.4 + 0.5) / 2)
    assert s["attacked"] == pytest.approx((0.2 + 0.25) / 2)
    assert s["f"] == pytest.approx((0.04 + 0.05) / 2)
    assert s["lambda"] == pytest.approx(0.2)            # the latest, not a mean
    assert s["elapsed_s"] == 250.0


def test_screen_reads_a_run_directory_and_refuses_a_bad_one(tmp_path):
    screening = _screening()
    run = tmp_path / "screen_rgcrl_Push_s0"   # not PickAndPlace: no grasp check
    run.mkdir()
    with pytest.raises(FileNotFoundError, match="progress.json"):
        screening.screen(run)
    (run / "progress.json").write_text(json.dumps({"curve": _curve()}))
    row = screening.screen(run, last=5)
    assert row["run"] == "screen_rgcrl_Push_s0" and row["clean"] == pytest.approx(0.3)
    assert "lift_share" not in row
    assert "| screen_rgcrl_Push_s0 | 5 | 12500 | 0.30 (5) | 0.15 | 0.030 | 0.200 | - |" in screening.table([row])
    with pytest.raises(ValueError, match="last"):
        screening.curve_summary(_curve(), last=0)
    with pytest.raises(ValueError, match="no evaluated epoch"):
        screening.curve_summary([{"epoch": 1, "env_steps": 50}], last=3)
