"""Checkpoint / resume, signals, interrupted writes, non-finite values, bad input."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from rgcrl_trl.run_files import atomic_torch_save, atomic_write_json, load_checkpoint
from rgcrl_trl.config import ConfigError, load_config, validate, validate_rgcrl
from rgcrl_trl.safety import NonFiniteError, NonFiniteGuard

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(Path(__file__).parent))
from test_recipes import TINY, load_recipe  # noqa: E402

RUN = [*TINY, "collector.epochs=3", "logger.backend=wandb"]  # 6 episodes, state.pt every 2


def _start(out, *extra):
    cmd = [sys.executable, str(ROOT / "recipes" / "td3_her.py"), *RUN, f"logger.out_dir={out}",
           "logger.exp_name=run", *extra]
    # not the wandb service of this process (an in-process run started one): each run its own
    env = {k: v for k, v in os.environ.items() if k != "WANDB_SERVICE"}
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)


def _wait_for_new_state(path, after=0.0, proc=None, timeout=600.0):
    # generous: on a starved machine (a suite at nice 19 beside trainings) a tiny run took
    # over 120 s to write its first state.pt; a run that ends without it fails at once
    t0 = time.time()
    while not (path.is_file() and path.stat().st_mtime_ns > after):
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"run ended before writing {path}:\n{proc.stdout.read()}")
        assert time.time() - t0 < timeout, f"no {path} after {timeout} s"
        time.sleep(0.02)
    return path.stat().st_mtime_ns


@pytest.mark.slow
def test_stop_kill_resume_repeats_the_uninterrupted_run(tmp_path):
    """SIGTERM -> clean stop with state.pt (exit 3); resume; SIGKILL after the next periodic
    state.pt; resume again: the run completes its 300 env steps with the same weights, counters,
    curve and final (clean and attacked) evaluation as an uninterrupted run, and logs to the
    same wandb run."""
    load_recipe("td3_her").main([*RUN, f"logger.out_dir={tmp_path / 'ref'}", "logger.exp_name=run"])
    ref = load_checkpoint(tmp_path / "ref" / "run" / "checkpoint.pt")

    out = tmp_path / "killed"
    state = out / "run" / "state.pt"
    proc = _start(out)
    _wait_for_new_state(state, proc=proc)
    proc.send_signal(signal.SIGTERM)
    log = proc.communicate(timeout=120)[0]
    assert proc.returncode == 3, log
    assert "[stopped]" in log and not (out / "run" / "summary.json").exists()
    mtime = state.stat().st_mtime_ns  # the stop wrote state.pt again, at its last episode

    proc = _start(out, "resume=true")
    _wait_for_new_state(state, after=mtime, proc=proc)
    proc.kill()  # SIGKILL: no handler runs
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL

    proc = _start(out, "resume=true")
    log = proc.communicate(timeout=300)[0]
    assert proc.returncode == 0, log
    assert "[resume]" in log
    summary = json.loads((out / "run" / "summary.json").read_text())
    assert summary["env_steps"] == 300 and summary["counters"]["optim_steps"] == 6 * 3
    got = load_checkpoint(out / "run" / "checkpoint.pt")
    assert got["counters"] == ref["counters"]
    for key in ref["loss"]:
        assert torch.equal(got["loss"][key], ref["loss"][key]), key
    ref_summary = json.loads((tmp_path / "ref" / "run" / "summary.json").read_text())
    assert [r["train/loss_qvalue"] for r in summary["curve"]] == \
        [r["train/loss_qvalue"] for r in ref_summary["curve"]]
    # the final evaluation, clean and attacked, depends on the weights and the test seed only
    # (issue 17: before, f differed after a SIGKILL and resume: 0.00271 against 0.00287)
    assert "eval_attacked/robustness" in summary["final"]
    assert summary["final"] == ref_summary["final"]
    assert not state.exists()  # checkpoint.keep_state=false: deleted once the run completed
    runs = {p.name.rsplit("-", 1)[-1] for p in (out / "run" / "wandb").glob("offline-run-*")}
    assert len(runs) == 1, runs  # three processes, one wandb run id


@pytest.mark.slow
def test_resume_refuses_bad_requests(tmp_path):
    recipe = load_recipe("td3_her")
    base = [*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}", "logger.exp_name=run"]
    with pytest.raises(ConfigError, match="no checkpoint to resume from.*state.pt"):
        recipe.main([*base, "resume=true"])
    recipe.main([*base, "checkpoint.keep_state=true"])
    with pytest.raises(ConfigError, match="already holds a run.*resume=true"):
        recipe.main(base)  # a fresh run never overwrites a saved one
    with pytest.raises(ValueError, match=r"different config.*optim\.lr_actor"):
        recipe.main([*base, "resume=true", "optim.lr_actor=0.5"])
    with pytest.raises(ValueError, match="completed run"):
        recipe.main([*base, "resume=true"])


def test_interrupted_write_keeps_the_previous_file(tmp_path, monkeypatch):
    path = tmp_path / "state.pt"
    atomic_torch_save({"format": 1, "kind": "state", "x": torch.ones(3)}, path)
    real_save = torch.save

    def dies_halfway(obj, fh, *a, **k):
        fh.write(b"PK\x03\x04 partial")
        raise KeyboardInterrupt  # e.g. a signal during the write

    monkeypatch.setattr(torch, "save", dies_halfway)
    with pytest.raises(KeyboardInterrupt):
        atomic_torch_save({"format": 1, "kind": "state", "x": torch.zeros(3)}, path)
    monkeypatch.setattr(torch, "save", real_save)
    assert torch.equal(load_checkpoint(path, kind="state")["x"], torch.ones(3))
    assert not (tmp_path / "state.pt.tmp").exists()


def test_failed_json_write_keeps_the_previous_file(tmp_path):
    path = tmp_path / "progress.json"
    atomic_write_json({"curve": [1.0]}, path)
    with pytest.raises(TypeError):  # a value json cannot write, as float() refuses it too
        atomic_write_json({"curve": [object()]}, path)
    assert json.loads(path.read_text()) == {"curve": [1.0]}
    assert not (tmp_path / "progress.json.tmp").exists()


class _Loss(torch.nn.Module):
    def __init__(self):
        super().__init__()
        self.w = torch.nn.Parameter(torch.ones(2))

    def forward(self, x):
        return TensorDict({"loss_critic": (self.w * x).sum()}, [])


def _guarded(mode):
    """``(compute_loss, loss, optimiser, guard)``: a trainer's loss entry point as the guard
    wraps it, and the loss module."""
    loss = _Loss()
    opt = torch.optim.Adam(loss.parameters(), lr=0.1)
    guard = NonFiniteGuard(loss, {"optim_critic": opt}, mode=mode)
    trainer = SimpleNamespace(_optim_count=41, collected_frames=2050, _modules={},
                              register_op=lambda *a: None,
                              register_module=lambda *a: None,
                              compute_loss=lambda td, method=None: loss(td))
    guard.register(trainer)
    return trainer.compute_loss, loss, opt, guard


def test_nonfinite_loss_raises_naming_term_and_step():
    compute, _, _, _ = _guarded("raise")
    with pytest.raises(NonFiniteError, match=r"loss_critic.*_Loss at learning step 41 \(env step 2050\)"):
        compute(torch.tensor([1.0, float("nan")]))


def test_nonfinite_gradient_raises_naming_optimiser_and_parameter():
    compute, loss, opt, _ = _guarded("raise")
    out = compute(torch.tensor([1.0, 2.0]))["loss_critic"]
    out.backward()
    loss.w.grad[1] = float("inf")
    with pytest.raises(NonFiniteError, match=r"gradient of w .*'optim_critic' at learning step 41"):
        opt.step()


def test_gradient_check_names_nan_and_passes_large_finite_gradients():
    """The fused-norm check: a NaN in one element is found and named; finite gradients whose
    squared norm overflows float32 are not mistaken for non-finite ones."""
    compute, loss, opt, _ = _guarded("raise")
    compute(torch.tensor([1.0, 2.0]))["loss_critic"].backward()
    loss.w.grad.copy_(torch.tensor([3e38, -3e38]))   # finite; the 2-norm overflows to inf
    opt.step()
    assert torch.isfinite(loss.w).all()
    opt.zero_grad()
    compute(torch.tensor([1.0, 2.0]))["loss_critic"].backward()
    loss.w.grad[0] = float("nan")
    with pytest.raises(NonFiniteError, match=r"gradient of w "):
        opt.step()


def test_skip_mode_drops_the_step_and_counts_it():
    compute, loss, opt, guard = _guarded("skip")
    compute(torch.tensor([1.0, float("nan")]))["loss_critic"].backward()
    before = loss.w.detach().clone()
    opt.step()
    assert torch.equal(loss.w.detach(), before) and guard.skipped == 1
    opt.zero_grad()
    compute(torch.tensor([1.0, 2.0]))["loss_critic"].backward()
    opt.step()  # finite: the step happens
    assert not torch.equal(loss.w.detach(), before) and guard.skipped == 1


def test_nonfinite_observation_names_the_key():
    _, _, _, guard = _guarded("skip")  # observations always raise
    batch = TensorDict({"observation": torch.zeros(50, 6), ("next", "reward"): torch.zeros(50, 1)},
                       [50])
    guard.check_batch(batch)
    batch["observation"][7, 2] = float("nan")
    with pytest.raises(NonFiniteError, match="'observation' at step 7 .*env step 2050"):
        guard.check_batch(batch)


CFG = ROOT / "recipes" / "config_td3_her.yaml"
RGCRL_CFG = ROOT / "recipes" / "config_rgcrl.yaml"


@pytest.mark.parametrize("override, field", [
    (["env.task=Stack2"], "env.task"),
    (["attack.delta_a=-0.1"], "attack.delta_a"),
    (["attack.delta_m=-1"], "attack.delta_m"),
    (["attack.omega=1.5"], "attack.omega"),
    (["attack.whitebox_steps=0"], "attack.whitebox_steps"),
    (["replay.batch_size=512", "replay.buffer_transitions=100"], "replay.batch_size"),
    (["optim.lr_critic=nan"], "optim.lr_critic"),
    (["optim.on_nonfinite=ignore"], "optim.on_nonfinite"),
    (["checkpoint.every_epochs=0"], "checkpoint.every_epochs"),
    (["resume=maybe"], "resume"),
    (["eval.final_episodes=-3"], "eval.final_episodes"),
])
def test_bad_input_fails_before_work(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        validate(load_config(CFG, override))


@pytest.mark.parametrize("override, field", [
    (["rgcac.beta=-0.1"], "rgcac.beta"),
    (["rgcac.lambda_init=0"], "rgcac.lambda_init"),
    (["rgcac.lr_lambda=-0.001"], "rgcac.lr_lambda"),
    (["rgcac.train_attack=critic"], "rgcac.train_attack"),
    (["rgcac.train_attack=nonsense"], "rgcac.train_attack"),
])
def test_bad_rgcrl_input_fails_before_work(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        validate_rgcrl(load_config(RGCRL_CFG, override))


@pytest.mark.slow
def test_same_seed_same_first_losses(tmp_path):
    """Determinism on CPU: two runs with one seed log identical losses at every epoch."""
    recipe = load_recipe("rgcrl")
    curves = []
    for name in ("a", "b"):
        recipe.main([*TINY, f"logger.out_dir={tmp_path}", "logger.backend=none",
                     f"logger.exp_name={name}"])
        curve = json.loads((tmp_path / name / "summary.json").read_text())["curve"]
        curves.append([{k: v for k, v in row.items() if k.startswith("train/")} for row in curve])
    assert curves[0] == curves[1] and "train/loss_lambda" in curves[0][0]


@pytest.mark.slow
def test_resume_after_a_kill_during_the_final_evaluation(tmp_path):
    """state.pt says every step is done but checkpoint.pt was never written: resuming writes
    the final artifacts without training one more episode."""
    recipe = load_recipe("td3_her")
    base = [*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}", "logger.exp_name=run",
            "checkpoint.keep_state=true"]
    recipe.main(base)
    run = tmp_path / "run"
    expected = load_checkpoint(run / "checkpoint.pt")
    (run / "checkpoint.pt").unlink()
    (run / "summary.json").unlink()
    assert recipe.main([*base, "resume=true"]).completed
    got = load_checkpoint(run / "checkpoint.pt")
    assert got["counters"] == expected["counters"] == {"collected_frames": 200, "optim_steps": 12}
    for key in expected["loss"]:
        assert torch.equal(got["loss"][key], expected["loss"][key]), key


@pytest.mark.slow
@pytest.mark.parametrize("recipe", ["rgcrl", "sac_her", "rddpg_her"])
def test_every_recipe_resumes_exactly(recipe, tmp_path):
    """SIGTERM after the first state.pt, resume: same weights as the uninterrupted run (the
    loss-side attacks' generators, lambda and the SAC temperature included)."""
    args = [*TINY, "logger.backend=none", "logger.exp_name=run"]
    load_recipe(recipe).main([*args, f"logger.out_dir={tmp_path / 'ref'}"])
    env = {k: v for k, v in os.environ.items() if k != "WANDB_SERVICE"}
    cmd = [sys.executable, str(ROOT / "recipes" / f"{recipe}.py"), *args,
           f"logger.out_dir={tmp_path / 'cut'}"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env=env)
    _wait_for_new_state(tmp_path / "cut" / "run" / "state.pt", proc=proc)
    proc.send_signal(signal.SIGTERM)
    log = proc.communicate(timeout=120)[0]
    assert proc.returncode == 3, log
    done = subprocess.run([*cmd, "resume=true"], cwd=ROOT, capture_output=True, text=True, env=env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    ref = load_checkpoint(tmp_path / "ref" / "run" / "checkpoint.pt")
    got = load_checkpoint(tmp_path / "cut" / "run" / "checkpoint.pt")
    assert got["counters"] == ref["counters"]
    for key in ref["loss"]:
        assert torch.equal(got["loss"][key], ref["loss"][key]), key


@pytest.mark.parametrize("recipe", ["rgcrl", "td3_her"])
def test_recipe_stops_on_a_nan_reward_before_any_parameter_moves(recipe, tmp_path, monkeypatch):
    """A NaN reinjected through the HER reward reaches the critic loss: the run stops at
    learning step 1 naming the batch entry, before any optimiser step, and writes no
    artifacts."""
    import rgcrl_trl.envs as envs

    forward = envs.GoalReward.forward
    monkeypatch.setattr(envs.GoalReward, "forward",
                        lambda self, *a, **k: forward(self, *a, **k) * float("nan"))
    with pytest.raises(ValueError, match=r"^\w+Loss\.value_loss: the entry \('next', 'reward'\) "
                                         r"holds non-finite values \(inf or nan\)$"):
        load_recipe(recipe).main([*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}",
                                   "logger.exp_name=run"])
    assert not (tmp_path / "run" / "checkpoint.pt").exists()
    assert not (tmp_path / "run" / "summary.json").exists()


@pytest.mark.slow
def test_state_holds_only_the_filled_episodes(tmp_path):
    """state.pt stores the 4 collected episodes, not the 20000 preallocated (a saved view would
    write the whole storage: 130 MB on Reach)."""
    load_recipe("td3_her").main([*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}",
                                 "logger.exp_name=run", "checkpoint.keep_state=true"])
    state = tmp_path / "run" / "state.pt"
    assert load_checkpoint(state, kind="state")["trainer"]["replay_buffer"]["len"] == 4
    assert state.stat().st_size < 10e6, state.stat().st_size


def test_old_state_layout_is_migrated_and_unknown_gaps_are_named():
    from rgcrl_trl.resume import migrate_trainer_state

    trainer = SimpleNamespace(_modules={"optimization_stepper": None})
    lam = {"state": {}, "param_groups": [{"lr": 1e-3}]}
    # the older hook layout: the dual step was a Trainer hook with its own optimiser state, the
    # loss-side attack a hook with a counter; both are the RGCAC stepper's now
    old = {"collector": {}, "loss_module": {}, "state": {},
           "optimization_stepper": {"update_counter": 7},
           "dual_variable_step": {"optimizer": lam}, "optim_batch_op0": {"count": 7}}
    new = migrate_trainer_state(old, trainer)
    assert new["optimization_stepper"] == {"update_counter": 7, "optimizer_lambda": lam}
    assert "dual_variable_step" not in new and "optim_batch_op0" not in new
    assert "optimizer_lambda" not in old["optimization_stepper"]  # the loaded dict is not mutated
    trainer._modules["replay_buffer"] = None
    with pytest.raises(ValueError, match=r"no saved state for \['replay_buffer'\]"):
        migrate_trainer_state(old, trainer)


def test_a_run_resumes_under_another_out_dir_but_not_with_other_settings():
    """The run is found by its directory: relative or absolute, moved or restored elsewhere,
    ``logger.out_dir`` may change on resume; a training setting may not."""
    from rgcrl_trl.resume import config_differences

    saved = {"logger": {"out_dir": "/old/machine/runs"}, "optim": {"lr_actor": 1e-3}}
    assert config_differences(saved, {"logger": {"out_dir": "runs"}, "optim": {"lr_actor": 1e-3}}) == []
    assert config_differences(saved, {"logger": {"out_dir": "runs"}, "optim": {"lr_actor": 2e-3}}) \
        == ["optim.lr_actor: 0.001 -> 0.002"]


@pytest.mark.slow
def test_a_run_trained_by_another_process_is_refused_until_it_dies(tmp_path):
    from rgcrl_trl.run_files import lock_run_dir, release_run_locks

    run = tmp_path / "run"
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time; from rgcrl_trl.run_files import "
         "lock_run_dir; lock_run_dir(sys.argv[1]); print('held', flush=True); time.sleep(60)",
         str(run)], cwd=ROOT, stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        recipe = load_recipe("td3_her")
        with pytest.raises(ConfigError, match=rf"being trained by another process \(pid {holder.pid}\)"):
            recipe.main([*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}",
                         "logger.exp_name=run"])
    finally:
        holder.kill()   # SIGKILL: the OS drops its lock
        holder.wait()
    lock_run_dir(run)   # free now
    lock_run_dir(run)   # and re-entrant in the process that holds it
    release_run_locks()


def test_a_config_saved_before_a_field_was_added_resumes_at_its_old_behaviour():
    from rgcrl_trl.resume import config_differences

    saved = {"rgcac": {"beta": 0.015}}
    assert config_differences(saved, {"rgcac": {"beta": 0.015, "train_attack": "mixed"}}) == []
    assert config_differences(saved, {"rgcac": {"beta": 0.015, "train_attack": "random"}}) == \
        ["rgcac.train_attack: None -> 'random'"]



@pytest.mark.slow
def test_a_portable_state_resumes_without_its_replay_buffer_and_says_so(tmp_path, capsys):
    """--save-portable / --restore-portable: the state less its buffer is smaller, keeps
    weights and counters, resumes a run on a "new machine" (its out dir gone) from an empty
    buffer, and the drop reaches the resumed run's state.pt and summary.json. A run with a
    state.pt of its own is never overwritten."""
    from rgcrl_trl.resume import without_replay
    from rgcrl_trl.run_files import REPLAY_DROPPED
    from rgcrl_trl.sweep import main as sweep

    recipe = load_recipe("td3_her")
    name = "td3_her_Reach_s0"
    old, carry = tmp_path / "runs", tmp_path / "carry"
    base = [*TINY, "logger.backend=none", f"logger.exp_name={name}", "checkpoint.keep_state=true"]
    recipe.main([*base, f"logger.out_dir={old}"])
    (old / name / "summary.json").unlink()   # an unfinished run, as the sweep sees it
    grid = ["--methods", "td3_her", "--tasks", "Reach", "--seeds", "0"]
    assert sweep([*grid, "--out", str(old), "--save-portable", str(carry)]) == 0
    exact = load_checkpoint(old / name / "state.pt", kind="state")
    portable = load_checkpoint(carry / f"{name}.pt", kind="state")
    buffer_bytes = sum(t.numel() * t.element_size() for t in TensorDict(
        exact["trainer"]["replay_buffer"]["episodes"], batch_size=[4]).values(True, True))
    saved = (old / name / "state.pt").stat().st_size - (carry / f"{name}.pt").stat().st_size
    assert saved >= 0.9 * buffer_bytes > 0
    assert exact["trainer"]["replay_buffer"]["len"] == 4 and portable["trainer"]["replay_buffer"]["len"] == 0
    assert portable[REPLAY_DROPPED] == [{"env_steps": 200, "transitions": 200}]
    for key, value in exact["trainer"]["loss_module"].items():
        assert torch.equal(portable["trainer"]["loss_module"][key], value), key
    assert portable["trainer"]["state"] == exact["trainer"]["state"]
    assert without_replay(portable)[REPLAY_DROPPED] == portable[REPLAY_DROPPED]  # no second drop

    (old / name / "checkpoint.pt").unlink()
    assert sweep([*grid, "--out", str(old), "--restore-portable", str(carry)]) == 0
    assert "has its own" in capsys.readouterr().out   # the exact state.pt stays
    assert load_checkpoint(old / name / "state.pt", kind="state")["trainer"]["replay_buffer"]["len"] == 4

    shutil.rmtree(old)   # the machine is replaced: only the carried file is left
    old = tmp_path / "new_machine" / "runs"   # and the runs live under another path there
    assert sweep([*grid, "--out", str(old), "--restore-portable", str(carry)]) == 0
    assert "restored" in capsys.readouterr().out
    done = recipe.main([*base, f"logger.out_dir={old}", "resume=true", "collector.epochs=3"])
    assert "replay buffer (200 transitions) was dropped at env step 200" in capsys.readouterr().out
    assert done.completed
    summary = json.loads((old / name / "summary.json").read_text())
    assert summary["config"]["logger"]["out_dir"] == str(old)
    assert summary["counters"]["collected_frames"] == 300
    assert summary[REPLAY_DROPPED] == [{"env_steps": 200, "transitions": 200}]
    # the default refill (25,000 transitions) is not reached in 2 episodes: no learning step
    assert summary["counters"]["optim_steps"] == 4 * 3
    resumed = load_checkpoint(old / name / "state.pt", kind="state")
    assert resumed["trainer"]["replay_buffer"]["len"] == 2   # only what it collected since
    assert resumed[REPLAY_DROPPED] == portable[REPLAY_DROPPED]
    twice = without_replay(resumed)[REPLAY_DROPPED]
    assert twice == [{"env_steps": 200, "transitions": 200}, {"env_steps": 300, "transitions": 100}]
    with pytest.raises(ValueError, match="needs a state.pt dict.*'checkpoint'"):
        without_replay(load_checkpoint(old / name / "checkpoint.pt"))


@pytest.mark.slow
def test_a_run_resumed_without_its_buffer_refills_it_before_learning_again(tmp_path, capsys):
    """replay.refill_transitions: after a resume from a portable state the restored policy
    collects that many transitions before the learning steps go on; where learning resumed is
    recorded with the drop; a run that kept its buffer learns after every episode."""
    from rgcrl_trl.resume import save_portable_state
    from rgcrl_trl.run_files import REPLAY_DROPPED

    recipe = load_recipe("td3_her")
    run = tmp_path / "run"
    base = [*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}", "logger.exp_name=run",
            "checkpoint.keep_state=true"]
    recipe.main(base)   # 4 episodes of 50 steps, 3 learning steps after each
    save_portable_state(run / "state.pt", run / "state.pt")
    (run / "checkpoint.pt").unlink()
    capsys.readouterr()
    done = recipe.main([*base, "resume=true", "collector.epochs=4", "replay.refill_transitions=100"])
    out = capsys.readouterr().out
    assert done.completed
    assert "[refill] the replay buffer was dropped at env step 200: 50 transitions stored" in out
    assert "learning resumes at env step 300" in out
    summary = json.loads((run / "summary.json").read_text())
    # episode 5 refills (50 < 100 stored), episodes 6-8 learn
    assert summary["counters"]["optim_steps"] == 4 * 3 + 3 * 3
    assert summary[REPLAY_DROPPED] == [{"env_steps": 200, "transitions": 200,
                                        "refill_transitions": 100, "learning_resumed_at": 300}]
    # its release says so: the checkpoint carries the record into the policy file and the index
    # (and a checkpoint of older code, which has it only in summary.json, is read from there)
    from rgcrl_trl.export import export_policy, write_index
    ckpt = torch.load(run / "checkpoint.pt", weights_only=True)
    assert ckpt[REPLAY_DROPPED] == summary[REPLAY_DROPPED]
    models = tmp_path / "models"
    meta = export_policy(run / "checkpoint.pt", models / "Reach" / "td3_her_s0.pt", commit="abc1234")
    del ckpt[REPLAY_DROPPED]
    (run / "old_code").mkdir()
    torch.save(ckpt, run / "old_code" / "checkpoint.pt")
    (run / "old_code" / "summary.json").write_text(json.dumps(summary))
    old = export_policy(run / "old_code" / "checkpoint.pt", models / "Reach" / "td3_her_s1.pt",
                        commit="abc1234")
    assert meta[REPLAY_DROPPED] == old[REPLAY_DROPPED] == summary[REPLAY_DROPPED]
    assert torch.load(models / "Reach" / "td3_her_s0.pt", weights_only=True)[REPLAY_DROPPED]
    index = write_index(models).read_text()
    assert "| 400 (buffer dropped at 200) |" in index
    assert f"--index {models.as_posix()}`" in index   # the command that rewrites this index
    # an exact resume of a run that kept its buffer never refills, whatever the setting
    done = recipe.main([*base, "resume=true", "collector.epochs=5", "replay.refill_transitions=100"])
    out = capsys.readouterr().out
    assert "[refill]" not in out and "from an empty buffer" not in out
    assert "dropped at env step 200 (on record) and refilled since" in out
    assert json.loads((run / "summary.json").read_text())["counters"]["optim_steps"] == 21 + 2 * 3
    with pytest.raises(ConfigError, match=r"replay.refill_transitions=-1 is invalid"):
        recipe.main([*base, "logger.exp_name=bad", "replay.refill_transitions=-1"])
