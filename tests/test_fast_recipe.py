"""The fast subset's end-to-end checks: one tiny RGCRL recipe run (100 env steps, 6 learning
steps, clean and attacked evaluations) and an exact resume of the same run stopped after its
first epoch. The long variants (every recipe, subprocesses, SIGKILL) are marked slow in
tests/test_reliability.py and tests/test_recipes.py."""
import json

import pytest
import torch

from rgcrl_trl.resume import RunState
from rgcrl_trl.run_files import load_checkpoint
from test_recipes import assert_final_is_what_the_policy_scores, load_recipe

RUN = ["collector.epochs=2", "collector.episodes_per_epoch=1", "collector.learning_steps=3",
       "eval.final_episodes=1", "eval.episodes=1", "replay.batch_size=32",
       "logger.progress_bar=false", "threads=1", "logger.backend=none",
       "checkpoint.every_epochs=1", "logger.exp_name=run"]


def curve_rows(summary_path):
    """A run's per-epoch curve without its wall-clock ``time/`` fields."""
    return [{k: v for k, v in row.items() if not k.startswith("time/")}
            for row in json.loads(summary_path.read_text())["curve"]]


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = tmp_path_factory.mktemp("ref")
    load_recipe("rgcrl").main([*RUN, f"logger.out_dir={out}"])
    return out / "run"


def test_tiny_rgcrl_run_trains_evaluates_and_reports_what_its_checkpoint_does(reference):
    summary = json.loads((reference / "summary.json").read_text())
    assert summary["env_steps"] == 100 and summary["counters"] == {
        "collected_frames": 100, "optim_steps": 6}
    assert [row["epoch"] for row in summary["curve"]] == [1, 2]
    last = summary["curve"][-1]
    assert last["train/optim_steps"] == 6
    assert last["train/lambda"] != 1.0 and last["train/f_mean"] > 0     # the dual step ran
    assert_final_is_what_the_policy_scores(reference)
    cfg = summary["config"]
    ckpt = load_checkpoint(reference / "checkpoint.pt")
    assert ckpt["normalizer"]["obs.count"] == 100
    # f stayed below beta at every actor step of so short a run: lambda fell from 1 (Eq. 26)
    assert last["train/f_mean"] < cfg["rgcac"]["beta"]
    assert float(ckpt["loss"]["log_lambda"]) < 0.0


def test_a_run_stopped_after_its_first_epoch_resumes_to_the_same_weights(reference, tmp_path,
                                                                          monkeypatch):
    """Stop at the first epoch boundary (what SIGTERM does: Trainer.request_stop, then
    state.pt), resume in a new recipe call: the same counters, losses, weights and lambda as
    the uninterrupted run."""
    save_and_stop = RunState.__call__

    def stop_after_first_save(self, batch=None):
        save_and_stop(self, batch)
        if self.path.is_file():
            self.trainer.request_stop("test")

    recipe = load_recipe("rgcrl")
    with monkeypatch.context() as m:
        m.setattr(RunState, "__call__", stop_after_first_save)
        stopped = recipe.main([*RUN, f"logger.out_dir={tmp_path}"])
    assert not stopped.completed
    run = tmp_path / "run"
    state = load_checkpoint(run / "state.pt", kind="state")
    assert state["trainer"]["state"]["collected_frames"] == 50
    assert recipe.main([*RUN, f"logger.out_dir={tmp_path}", "resume=true"]).completed
    ref, got = load_checkpoint(reference / "checkpoint.pt"), load_checkpoint(run / "checkpoint.pt")
    assert got["counters"] == ref["counters"]
    assert ref["loss"].keys() == got["loss"].keys()
    for key in ref["loss"]:
        assert torch.equal(got["loss"][key], ref["loss"][key]), key
    assert curve_rows(run / "summary.json") == curve_rows(reference / "summary.json")


def test_evaluating_less_often_changes_nothing_that_is_learned(reference, tmp_path):
    """The per-epoch evaluation has its own env and attack generator: testing every second
    epoch (the tuned protocol's ``eval.every_epochs=2``) trains the same weights and dual
    variable as testing every epoch, and its curve is the reference's even epochs."""
    recipe = load_recipe("rgcrl")
    assert recipe.main([*RUN, f"logger.out_dir={tmp_path}", "eval.every_epochs=2"]).completed
    ref = load_checkpoint(reference / "checkpoint.pt")
    got = load_checkpoint(tmp_path / "run" / "checkpoint.pt")
    assert got["counters"] == ref["counters"]
    for key in ref["loss"]:
        assert torch.equal(got["loss"][key], ref["loss"][key]), key
    got_curve = curve_rows(tmp_path / "run" / "summary.json")
    assert got_curve == curve_rows(reference / "summary.json")[1:]
