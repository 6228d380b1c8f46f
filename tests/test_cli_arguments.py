"""Command-line tools refuse bad arguments with argparse's usage line and exit code 2, not a traceback."""

from __future__ import annotations

import subprocess
import sys

import pytest

from torchrl_residual.envs.robot.gains import GAIN_PRESETS, ImpedanceGains


def _main(module: str):
    import importlib

    return importlib.import_module(module).main


CASES = [
    ("torchrl_residual.envs.tools.nominal_check", ["--gains", "medium"], "invalid choice: 'medium'"),
    ("torchrl_residual.envs.tools.nominal_check", ["--config", "{bad json"], "--config: not valid JSON"),
    ("torchrl_residual.envs.tools.nominal_check", ["--config", "[1, 2]"], "expected a JSON object"),
    ("torchrl_residual.envs.tools.nominal_check", ["--episodes", "0"], "--episodes: expected >= 1, got 0"),
    ("torchrl_residual.envs.tools.nominal_check", ["--num-basis", "two"], "expected an integer, got 'two'"),
    ("torchrl_residual.envs.tools.video", ["--out", "x.mp4", "--height", "0"], "--height: expected >= 16"),
    ("torchrl_residual.envs.tools.video", ["--out", "x.mp4", "--gains", "soft"], "invalid choice: 'soft'"),
    ("torchrl_residual.envs.tools.nominal_check", ["--task", "nope"], "--task: unknown task 'nope'"),
    ("torchrl_residual.envs.tools.video", ["--out", "x.mp4", "--task", "nope"], "--task: unknown task"),
    ("torchrl_residual.demos.record", ["--out", "d.npz", "--task", "nope"], "--task: unknown task 'nope'"),
    ("torchrl_residual.diagnostics.scripted", ["--episodes", "0"], "--episodes: expected >= 1"),
    ("torchrl_residual.diagnostics.step_response", ["--lead", "-1"], "expected >= 0"),
    ("torchrl_residual.diagnostics.deviations", ["--starts", "0"], "--starts: expected >= 1, got 0"),
    ("torchrl_residual.diagnostics.deviations", ["--delta", "1.5"], "--delta: expected a number in (0, 1]"),
    ("torchrl_residual.diagnostics.deviations", ["--steps", "-3"], "--steps: expected >= 0"),
    ("torchrl_residual.demos.record", ["--out", "d.npz", "--num-demos", "1"], "--num-demos: expected >= 2"),
    ("torchrl_residual.demos.record", ["--out", "d.npz", "--seed", "x"], "expected an integer, got 'x'"),
    ("torchrl_residual.promp.plot", ["missing.npz"], "no such file: 'missing.npz'"),
    ("torchrl_residual.promp.plot", ["--num-basis", "1"], "--num-basis: expected >= 2"),
    ("torchrl_residual.promp.plot", ["--cond-std", "0"], "--cond-std: expected > 0"),
    ("torchrl_residual.promp.plot", ["--cond-std", "nan"], "expected a finite number"),
]


IDS = [f"{module.split('.')[-1]} {argv[0]}" for module, argv, _ in CASES]


@pytest.mark.parametrize("module, argv, message", CASES, ids=IDS)
def test_bad_arguments_print_usage_and_the_problem(module, argv, message, capsys):
    with pytest.raises(SystemExit) as exit_info:
        _main(module)(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage:") and message in err


def test_a_demonstration_file_that_does_not_load_is_an_argument_error(tmp_path, capsys):
    from torchrl_residual.promp.plot import main

    bad = tmp_path / "bad.csv"
    bad.write_text("not,a,demonstration\n1,2\n")
    with pytest.raises(SystemExit) as exit_info:
        main([str(bad), "--out", str(tmp_path / "p.png")])
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("usage:") and "demos: " in err and "Traceback" not in err


def test_gain_choices_are_the_presets_of_the_code():
    """``--gains`` lists every preset ``ImpedanceGains.preset`` accepts, and each builds."""
    for name in GAIN_PRESETS:
        assert isinstance(ImpedanceGains.preset(name), ImpedanceGains)
    assert ImpedanceGains.preset("stiff") == ImpedanceGains.high()
    with pytest.raises(ValueError, match="unknown name 'medium'"):
        ImpedanceGains.preset("medium")


def test_a_tool_run_as_a_module_warns_of_nothing():
    """``python -m`` a diagnostics tool imports it once (no runpy warning about the package)."""
    out = subprocess.run(
        [sys.executable, "-W", "error::RuntimeWarning", "-m", "torchrl_residual.diagnostics.scripted", "-h"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert "RuntimeWarning" not in out.stderr and out.stdout.startswith("usage:")
