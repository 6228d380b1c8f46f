"""The residual stack on the Panda env (``torchrl_residual.envs.make_env``).

``check_env_specs`` for every gate with ``PoseComposition``, alone, in ``SerialEnv(2)`` and in
``ParallelEnv(2)`` whose sub-envs end episodes at different steps; per-env nominal and phase across partial
resets. A ParallelEnv is slow to start, so two gates run in the default suite and the rest are marked slow.
"""

from __future__ import annotations

import functools

import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_residual.testing import TEST_GATES, synthetic_promp
from torchrl_residual.transforms import (
    PoseComposition,
    ProMPNominal,
    make_residual_env,
)

envs = pytest.importorskip("torchrl_residual.envs")
# the synthetic ProMP's start region is not the Panda scene's: ProMPNominal warns (once per ProMP)
pytestmark = pytest.mark.filterwarnings("ignore:ProMPNominal. a start position lies outside")

PROMP, ORIENTATION = synthetic_promp()
STEPS = 10  # nominal_steps: the phase reaches 1 within a short test episode
GATES = TEST_GATES


def make_panda(gate: str, max_steps: int = 3, seed: int = 0):
    """The full stack on a Panda env truncating after ``max_steps`` policy steps."""
    return make_residual_env(
        envs.make_env(seed=seed, max_steps=max_steps),
        ProMPNominal(PROMP, ORIENTATION, nominal_steps=STEPS),
        GATES[gate](),
        PoseComposition(0.01, 0.1),
        policy_obs_keys=("ee_pose",),
        include_phase=True,
    )


def _check_rollout(rollout, horizons):
    """Per-env step counts restart at that env's own horizon; phase and nominal weights follow them."""
    steps = rollout["step_count"].squeeze(-1)  # [2, T]
    for row, horizon in zip(steps.tolist(), horizons):
        assert row == [t % horizon for t in range(len(row))]
    torch.testing.assert_close(rollout["phase"].squeeze(-1), (steps.float() / STEPS).clamp(0, 1))
    w = rollout["nominal_weights"]
    torch.testing.assert_close((w[:, 1:] != w[:, :-1]).any(-1), steps[:, 1:] == 0)  # only at own resets
    # at z = 0 the conditioned nominal starts at the observed interest position (identity grasp, 1 mm)
    start = steps == 0
    torch.testing.assert_close(
        rollout["nominal_pose"][start][:, :3], rollout["interest_pose"][start][:, :3], atol=3e-3, rtol=0
    )


@pytest.mark.parametrize("gate", list(GATES))
def test_single_and_serial_env_check(gate):
    env = make_panda(gate)
    check_env_specs(env, seed=0)
    assert env.action_spec.shape == (6,) and env.observation_spec["observation"].shape == (8,)
    env.close(raise_if_closed=False)
    serial = SerialEnv(2, [functools.partial(make_panda, gate, 2), functools.partial(make_panda, gate, 3, 1)])
    try:
        check_env_specs(serial, seed=0)
        rollout = serial.rollout(7, break_when_any_done=False)
        _check_rollout(rollout, (2, 3))
    finally:
        serial.close(raise_if_closed=False)


PARALLEL_FAST = ["variance", "time"]


def _parallel(gate):
    env = ParallelEnv(
        2,
        [functools.partial(make_panda, gate, 2), functools.partial(make_panda, gate, 3, 1)],
        mp_start_method="fork",
    )
    try:
        check_env_specs(env, seed=0)
        rollout = env.rollout(7, break_when_any_done=False)
        _check_rollout(rollout, (2, 3))
        if gate == "time":  # beta(t) = max(0, (4 - t) / 4) at each env's own step count
            expected = (1.0 - rollout["step_count"].float() / 4).clamp_min(0)
            torch.testing.assert_close(rollout["beta"], expected)
    finally:
        env.close(raise_if_closed=False)


@pytest.mark.parametrize("gate", PARALLEL_FAST)
def test_parallel_env_check(gate):
    _parallel(gate)


@pytest.mark.slow
@pytest.mark.parametrize("gate", [g for g in GATES if g not in PARALLEL_FAST])
def test_parallel_env_check_other_gates(gate):
    _parallel(gate)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
