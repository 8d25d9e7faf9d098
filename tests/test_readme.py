"""The README's "Using the pieces in your own TorchRL pipeline" snippets run as written."""
import pytest
import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parents[1] / "README.md"


def _snippets() -> list[str]:
    text = README.read_text()
    start = text.index("## Using the pieces in your own TorchRL pipeline")
    section = text[start:text.index("\n## ", start + 1)]
    return re.findall(r"```python\n(.*?)```", section, flags=re.S)


@pytest.mark.slow
def test_readme_pipeline_snippets_run():
    from rgcrl_trl.envs import goal_reward_fn, make_env

    snippets = _snippets()
    assert len(snippets) == 3, "the README section's code blocks changed: update this test"
    torch.manual_seed(0)
    source = make_env("Push", seed=1)
    # what the snippets leave to the reader: a collected episode, the env's reward, T
    episode = source.rollout(50, break_when_any_done=False).exclude("collector")
    ns = {"episode": episode, "episodes": torch.stack([episode, episode]),
          "reward_fn": goal_reward_fn(source), "T": 50}
    for code in snippets:
        exec(compile(code, str(README), "exec"), ns)  # noqa: S102 - our own README
    assert ns["batch"].batch_size == torch.Size([256])
    assert "observation_perturbed" in ns["batch"].keys()
    assert {"loss_qvalue", "loss_actor", "loss_lambda"} <= set(ns["losses"].keys())
    assert any(p.grad is not None and p.grad.abs().sum() > 0
               for p in ns["loss"].actor_network_params.values(True, True))
    f = ns["rollout"]["next", "f"] if ("next", "f") in ns["rollout"].keys(True) \
        else ns["rollout"]["f"]
    assert f.shape[0] == 50 and torch.isfinite(f).all() and (f >= 0).all()
