"""The transforms and the ProMP work without the simulator and the training stack (the core install).

Each check runs in a fresh interpreter in which the simulator's, the plotting and the training stack's
packages are absent: ``sys.modules[name] = None`` makes ``import name`` raise and
``importlib.util.find_spec(name)`` return ``None``, as when the package is not installed.
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

#: What the core install (``pip install torchrl-residual``) does not bring.
ABSENT = ("mujoco", "dm_control", "matplotlib", "hydra", "omegaconf", "wandb", "imageio", "tqdm")

HIDE = f"""
import sys
for name in {ABSENT!r}:
    sys.modules[name] = None
"""


def _run(code: str) -> subprocess.CompletedProcess:
    script = HIDE + textwrap.dedent(code)
    return subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)


def test_hiding_a_package_makes_its_import_fail():
    result = _run("import mujoco\n")
    assert result.returncode != 0 and "ModuleNotFoundError" in result.stderr


CORE_MODULES = ("torchrl_residual.transforms", "torchrl_residual.promp", "torchrl_residual.geometry",
                "torchrl_residual.testing", "torchrl_residual.demos")  # fmt: skip


@pytest.fixture(scope="module")
def core_imports() -> dict[str, str]:
    """Each core module imported in one interpreter, in turn: ``{module: "" or its traceback}``. A hidden
    package stays unimportable for every later module, so one interpreter checks each as a fresh one would."""
    result = _run(
        f"""
        import importlib, json, traceback
        out = {{}}
        for module in {CORE_MODULES!r}:
            try:
                importlib.import_module(module)
                out[module] = ""
            except Exception:
                out[module] = traceback.format_exc()
        print(json.dumps(out))
        """
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return json.loads(result.stdout.splitlines()[-1])


@pytest.mark.parametrize("module", CORE_MODULES)
def test_core_modules_import_without_the_simulator_and_training_stack(core_imports, module):
    assert core_imports[module] == "", core_imports[module][-2000:]


def test_a_residual_env_runs_on_the_core_install():
    """ProMP fitted, nominal, variance gate and pose composition on the physics-free toy env."""
    result = _run(
        """
        import torch
        from torchrl.envs.utils import check_env_specs
        from torchrl_residual.testing import PoseLagEnv, synthetic_promp
        from torchrl_residual.transforms import PoseComposition, ProMPNominal, VarianceGate, make_residual_env

        promp, orientation = synthetic_promp()
        env = make_residual_env(
            PoseLagEnv(), ProMPNominal(promp, orientation, nominal_steps=20), VarianceGate(eps=0.002),
            PoseComposition(max_delta_pos=0.01, max_delta_rot=0.1),
        )
        check_env_specs(env, seed=0)
        rollout = env.rollout(20)
        assert torch.isfinite(rollout["next", "reward"]).all()
        print(rollout.shape[0], float(rollout["beta"].max()))
        """
    )
    assert result.returncode == 0, result.stderr[-2000:]
    steps, beta_max = result.stdout.splitlines()[-1].split()
    assert int(steps) == 20 and 0.0 <= float(beta_max) <= 1.0


def test_the_geometry_matches_pytorch_kinematics_when_both_are_loaded():
    """The rotation conversions loaded on their own are the package's functions, value for value."""
    import pytorch_kinematics.transforms as pkt
    import torch

    from torchrl_residual import geometry

    q = geometry.quat_normalize(torch.randn(16, 4, generator=torch.Generator().manual_seed(0)))
    torch.testing.assert_close(
        geometry.quat_to_axis_angle(q), pkt.quaternion_to_axis_angle(geometry.quat_canonical(q))
    )
    torch.testing.assert_close(geometry.quat_to_matrix(q), pkt.quaternion_to_matrix(q))
