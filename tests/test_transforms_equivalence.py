"""Inner and outer residual stacks give the same rollout (TorchRL's batched-equivalence test pattern).

``TransformedEnv(SerialEnv(2, base), stack)`` runs one stack over a batch of 2 with partial resets (the
``"_reset"`` mask); ``SerialEnv(2, lambda: TransformedEnv(base, stack))`` runs one unbatched stack per
worker, each reset fully. With the same seeds and a non-zero residual policy both must agree entry by entry.
"""

from __future__ import annotations

import functools
import warnings

import pytest
import torch
from tensordict import assert_allclose_td
from tensordict.nn import TensorDictModule
from torchrl.envs import SerialEnv

from torchrl_residual.testing import PoseLagEnv, synthetic_promp
from torchrl_residual.transforms import (
    PoseComposition,
    ProMPNominal,
    TimeGate,
    VarianceGate,
    make_residual_env,
)

PROMP, ORIENTATION = synthetic_promp()
GRASP = torch.tensor([0.0, 0.0, 0.1, 0.0, 1.0, 0.0, 0.0])
HORIZONS = (4, 6)  # the sub-envs end episodes at different steps
GATES = {"variance": lambda: VarianceGate(0.03), "time": lambda: TimeGate(3)}  # time: fractional alpha


def _stack(env, gate):
    return make_residual_env(
        env,
        ProMPNominal(PROMP, ORIENTATION, grasp=GRASP, nominal_steps=5),
        GATES[gate](),
        PoseComposition(0.01, 0.1),
        policy_obs_keys=("ee_pose",),
        include_phase=True,
    )


def _base(horizon):
    return PoseLagEnv(horizon=horizon, grasp=GRASP, lag=0.7)


class _Residual(torch.nn.Module):
    """A fixed, non-zero residual in (-1, 1) that depends on the observation (pose and phase)."""

    def __init__(self):
        super().__init__()
        gen = torch.Generator().manual_seed(0)
        self.register_buffer("weight", torch.randn(6, 8, generator=gen))

    def forward(self, observation):
        return torch.tanh(20.0 * observation @ self.weight.T + 0.3)


@pytest.mark.parametrize("gate", list(GATES))
def test_inner_and_outer_stacks_agree(gate):
    fns = [functools.partial(_base, h) for h in HORIZONS]
    outer = _stack(SerialEnv(2, fns), gate)
    inner = SerialEnv(2, [lambda h=h: _stack(_base(h), gate) for h in HORIZONS])
    policy = TensorDictModule(_Residual(), ["observation"], ["action"])
    rollouts = []
    try:
        for env in (outer, inner):
            env.set_seed(0)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                rollouts.append(env.rollout(9, policy, break_when_any_done=False))
    finally:
        outer.close(raise_if_closed=False)
        inner.close(raise_if_closed=False)
    a, b = rollouts
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    assert_allclose_td(a, b)
    # the rollout crosses a partial reset of each sub-env, and the residual is not zero
    steps = a["step_count"].squeeze(-1)
    assert steps[0].tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 0]
    assert steps[1].tolist() == [0, 1, 2, 3, 4, 5, 0, 1, 2]
    assert a["action"].abs().min() > 0.05
    # the sub-envs start apart (seeded differently), so a mix-up of rows would show
    start = a["interest_pose"][:, 0, :3]
    assert (start[0] - start[1]).abs().max() > 1e-3
    # the residual reaches the env: the env action differs from what a zero residual would send
    assert (a["next", "env_action"][..., :3] - a["nominal_pose"][..., :3]).abs().max() > 1e-3
