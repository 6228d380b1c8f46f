"""The docs' examples run as printed (``docs/examples/``; the pendulum one in test_transforms_example.py)."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

EXAMPLES = Path(__file__).resolve().parents[1] / "docs" / "examples"


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, EXAMPLES / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_dm_control_example_nominal_reaches_the_target_and_the_gate_delays_the_residual(capsys):
    example = _load("residual_dm_control")
    check_env_specs(example.make_env())
    torch.manual_seed(0)  # the random residuals
    results = example.main(steps=200)
    assert "nominal (zero residual): return" in capsys.readouterr().out
    nominal, idle, noisy = (
        results["nominal (zero residual)"],
        results["no control"],
        results["gated, random residuals"],
    )
    assert nominal["final |p|"] < 0.02 < idle["final |p|"]  # the PD law brings the mass into the target
    assert nominal["return"] > idle["return"] + 50
    assert nominal["beta"][:50] == [0.0] * 50 and set(nominal["beta"][50:]) == {1.0}  # DelayedGate(50)
    assert noisy["return"] != nominal["return"]  # the residual reaches the env once the gate opens


def test_dm_control_example_composes_alpha_nominal_plus_scaled_residual():
    example = _load("residual_dm_control")
    env = example.make_env(start_step=0, scale=0.5)
    td = env.reset()
    td["action"] = torch.full((2,), 0.4)
    out = env.step(td)
    expected = (td["nominal_action"] + 0.5 * 0.4).clamp(-1.0, 1.0)  # alpha = beta = 1 from step 0
    torch.testing.assert_close(out["next", "env_action"].float(), expected)  # what the env received


def test_promp_csv_example_fits_the_exported_takes_and_draws_the_figure(tmp_path, capsys):
    example = _load("promp_from_csv")
    takes = example.export_shipped(tmp_path / "takes")
    assert sorted(p.name for p in takes.iterdir()) == [f"take_{i}.csv" for i in range(5)]
    result = example.main(["--csv-dir", str(takes), "--out", str(tmp_path / "promp.png")])
    assert result["demonstrations"] == 5 and result["samples"] == [591, 674, 583, 569, 661]
    assert result["num_basis"] in (4, 6, 8, 10, 12, 15, 20)
    assert (tmp_path / "promp.png").stat().st_size > 10_000
    # every demonstration ends at the goal: the spread there is a fraction of a millimetre, at the start cm
    assert max(result["std_goal_mm"]) < 1.0 < 5.0 < min(result["std_start_mm"])
    assert "basis functions by held-out log-likelihood" in capsys.readouterr().out


def test_promp_csv_example_refuses_a_missing_folder(tmp_path):
    example = _load("promp_from_csv")
    with pytest.raises(SystemExit):
        example.main(["--csv-dir", str(tmp_path / "absent")])


def test_a_urdf_chain_is_checked_against_the_controllers_chain(capsys, tmp_path):
    example = _load("chain_from_urdf")
    result = example.main(["--samples", "50"])  # the URDF written from Franka's DH table
    assert "50 random configurations" in capsys.readouterr().out
    assert result["max_position_m"] < 1e-6 and result["max_rotation_rad"] < 1e-6  # float32 URDF chain
    shifted = example.dh_urdf().replace('xyz="0.0 0.0 0.1034"', 'xyz="0.0 0.0 0.1044"')  # TCP 1 mm further
    path = tmp_path / "panda.urdf"
    path.write_text(shifted)
    assert example.main([str(path), "--samples", "20"])["max_position_m"] > 9e-4
    with pytest.raises(SystemExit):
        example.main([str(tmp_path / "missing.urdf")])
