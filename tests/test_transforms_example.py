"""The reuse example: NominalPolicy + DelayedGate + ResidualAction on TorchRL's own PendulumEnv."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

EXAMPLE = Path(__file__).resolve().parents[1] / "docs" / "examples" / "residual_pendulum.py"


def _load():
    spec = importlib.util.spec_from_file_location("residual_pendulum", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_pendulum_example_runs_and_swings_up(capsys):
    example = _load()
    check_env_specs(example.make_env())
    results = example.main(steps=100)
    assert "pendulum from th" in capsys.readouterr().out
    nominal = results["nominal"]
    assert abs(nominal["start th"]) > 3.0  # starts hanging down
    assert nominal["final |th|"] < 0.05  # the energy-based nominal swings it up
    assert nominal["beta"] == [0.0, 1.0]  # DelayedGate(20): residual off, then on
    assert results["random residual"]["return"] != nominal["return"]


def test_pendulum_residual_composition():
    example = _load()
    env = example.make_env(start_step=0, scale=0.5)
    td = env.reset()
    td["action"] = torch.ones(1)
    out = env.step(td)
    expected = (td["nominal_action"] + 0.5).clamp(-2.0, 2.0)  # alpha = beta = 1 from step 0
    torch.testing.assert_close(out["next", "env_action"], expected)
    assert out["observation"].shape == (3,)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])


def test_the_transforms_page_example_runs():
    """docs/transforms.md's example, as printed there: the Panda residual env from the shipped demos."""
    import contextlib
    import io
    import re

    page = (EXAMPLE.parents[1] / "transforms.md").read_text()
    code = re.search(r"## Example\n\n```python\n(.*?)```", page, re.S).group(1)
    out = io.StringIO()
    torch.manual_seed(0)  # the random residuals
    with contextlib.redirect_stdout(out):
        exec(compile(code, "docs/transforms.md", "exec"), {})
    assert out.getvalue().split() == ["torch.Size([100,", "6])", "torch.Size([100,", "7])"]
