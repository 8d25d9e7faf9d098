"""A damaged state.pt on resume=true: a one-line error naming the file and what to do."""
import sys
from pathlib import Path

import pytest
import torch

from rgcrl_trl.run_files import DamagedFileError, atomic_torch_save, load_checkpoint

sys.path.insert(0, str(Path(__file__).parent))
from test_recipes import TINY, load_recipe  # noqa: E402


def _damaged_copies(tmp_path):
    whole = tmp_path / "whole.pt"
    atomic_torch_save({"format": 1, "kind": "state", "x": torch.ones(1000)}, whole)
    data = whole.read_bytes()
    return {"truncated": data[: len(data) // 2], "a few bytes": data[:10], "empty": b""}


@pytest.mark.parametrize("damage", ["truncated", "a few bytes", "empty"])
def test_a_damaged_state_on_resume_is_one_line_naming_the_file(damage, tmp_path, capsys):
    from rgcrl_trl.pipeline import cli

    state = tmp_path / "run" / "state.pt"
    state.parent.mkdir()
    state.write_bytes(_damaged_copies(tmp_path)[damage])
    recipe = load_recipe("td3_her")
    argv = [*TINY, "logger.backend=none", f"logger.out_dir={tmp_path}", "logger.exp_name=run",
            "resume=true"]
    assert cli(recipe.main, argv) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("error: ") and str(state) in err
    assert "is damaged (truncated?): delete it to start over, or restore it from a copy" in err


def test_load_checkpoint_tells_a_damaged_file_from_a_refused_one(tmp_path):
    path = tmp_path / "state.pt"
    path.write_bytes(_damaged_copies(tmp_path)["truncated"])
    with pytest.raises(DamagedFileError, match="state.pt' is damaged"):
        load_checkpoint(path, kind="state")
    path.write_bytes(b"")
    with pytest.raises(DamagedFileError, match="damaged"):   # not an IndexError
        load_checkpoint(path, kind="state")
