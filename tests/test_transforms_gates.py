"""Gates (paper Sec. III-E): exact alpha/beta on crafted inputs, parameter checks, env spec checks."""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_residual.testing import TEST_GATES, PoseLagEnv
from torchrl_residual.transforms import (
    AlwaysOnGate,
    DelayedGate,
    DistanceGate,
    NominalOnlyGate,
    NominalPolicy,
    PoseComposition,
    TimeGate,
    VarianceGate,
    make_residual_env,
)


def _ab(gate, **entries):
    batch = next(iter(entries.values())).shape[:-1]
    td = gate(TensorDict(entries, batch_size=batch))
    assert td["alpha"].dtype == torch.float32 and td["beta"].shape == (*batch, 1)
    return td["alpha"].squeeze(-1).tolist(), td["beta"].squeeze(-1).tolist()


def test_always_on_and_nominal_only():
    x = torch.zeros(3, 1)
    assert _ab(AlwaysOnGate(), x=x) == ([1.0] * 3, [1.0] * 3)
    assert _ab(NominalOnlyGate(), x=x) == ([1.0] * 3, [0.0] * 3)


def test_variance_gate_eq1():
    std = torch.tensor([[0.05, 0.02, 0.03], [0.05, 0.011, 0.03], [0.01, 0.5, 0.5], [0.0101, 0.0101, 0.0101]])
    alpha, beta = _ab(VarianceGate(eps=0.011), nominal_std=std)
    assert alpha == [1.0] * 4
    assert beta == [0.0, 1.0, 1.0, 1.0]  # min_i sigma_i <= eps, the boundary included
    assert _ab(VarianceGate(eps=0.01), nominal_std=std)[1] == [0.0, 0.0, 1.0, 0.0]


def test_distance_gate():
    pose = torch.zeros(4, 7)
    pose[:, 3] = 1.0
    pose[:, 0] = torch.tensor([0.0, 0.019, 0.021, 0.5])
    alpha, beta = _ab(DistanceGate(threshold=0.02), interest_pose=pose)
    assert beta == [1.0, 1.0, 0.0, 0.0] and alpha == [0.0, 0.0, 1.0, 1.0]
    alpha, beta = _ab(DistanceGate(threshold=0.02, goal=(0.5, 0.0, 0.0)), interest_pose=pose)
    assert beta == [0.0, 0.0, 0.0, 1.0] and alpha == [1.0, 1.0, 1.0, 0.0]


def test_time_gate_as_printed():
    t = torch.tensor([[0], [5], [10], [20], [30]])
    alpha, beta = _ab(TimeGate(settling_steps=20), step_count=t)
    assert beta == pytest.approx([1.0, 0.75, 0.5, 0.0, 0.0])  # max(0, (T - t) / T), decreasing
    assert alpha == pytest.approx([0.0, 0.25, 0.5, 1.0, 1.0])


def test_delayed_gate():
    t = torch.tensor([[0], [39], [40], [99]])
    assert _ab(DelayedGate(start_step=40), step_count=t) == ([1.0] * 4, [0.0, 0.0, 1.0, 1.0])
    assert _ab(DelayedGate(start_step=0), step_count=t)[1] == [1.0] * 4


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: VarianceGate(0.0), "eps"),
        (lambda: VarianceGate(-1e-3), "eps"),
        (lambda: DistanceGate(0.0), "threshold"),
        (lambda: DistanceGate(0.1, goal=(0.0, 0.0)), "goal"),
        (lambda: TimeGate(0), "settling_steps"),
        (lambda: DelayedGate(-1), "start_step"),
    ],
)
def test_bad_parameters(make, match):
    with pytest.raises(ValueError, match=match):
        make()


def test_missing_input_key_at_spec_time():
    env = PoseLagEnv()
    with pytest.raises(ValueError, match="nominal_std"):
        make_residual_env(env, _fixed_nominal(), VarianceGate(0.01), PoseComposition(0.01, 0.1))


class _GoalNominal(torch.nn.Module):
    """Nominal at the goal with a std that shrinks with the distance to it (for the variance gate)."""

    def forward(self, ee_pose):
        goal = torch.zeros_like(ee_pose)
        goal[..., 3] = 1.0
        return goal, ee_pose[..., :3].abs()


def _fixed_nominal(with_std=False):
    out_keys = ["nominal_pose", "nominal_std"] if with_std else ["nominal_pose"]
    module = _GoalNominal() if with_std else _GoalNominalPoseOnly()
    return NominalPolicy(TensorDictModule(module, ["ee_pose"], out_keys), out_key="nominal_pose")


class _GoalNominalPoseOnly(_GoalNominal):
    def forward(self, ee_pose):
        return super().forward(ee_pose)[0]


GATES = TEST_GATES


def make_env(gate: str, horizon: int = 6, batch=(), dtype=torch.float32):
    env = PoseLagEnv(batch_size=batch, horizon=horizon, dtype=dtype)
    return make_residual_env(env, _fixed_nominal(with_std=True), GATES[gate](), PoseComposition(0.01, 0.1))


@pytest.mark.parametrize("gate", list(GATES))
def test_single_and_serial_env_check(gate):
    check_env_specs(make_env(gate))
    check_env_specs(make_env(gate, batch=(3,), dtype=torch.float64))
    env = SerialEnv(2, [functools.partial(make_env, gate, 4), functools.partial(make_env, gate, 7)])
    check_env_specs(env)
    rollout = env.rollout(10, break_when_any_done=False)
    counts = rollout["next", "step_count"].squeeze(-1)
    assert counts[0].tolist() == [1, 2, 3, 4, 1, 2, 3, 4, 1, 2]
    assert counts[1].tolist() == [1, 2, 3, 4, 5, 6, 7, 1, 2, 3]
    env.close()


@pytest.mark.parametrize("gate", list(GATES))
def test_parallel_env_check(gate):
    env = ParallelEnv(
        2,
        [functools.partial(make_env, gate, 4), functools.partial(make_env, gate, 7)],
        mp_start_method="fork",
    )
    try:
        check_env_specs(env)
        rollout = env.rollout(9, break_when_any_done=False)
        counts = rollout["next", "step_count"].squeeze(-1)
        assert counts[1].tolist() == [1, 2, 3, 4, 5, 6, 7, 1, 2]
        if gate == "time":  # beta(t) = max(0, (4 - t) / 4) at each env's own step count
            expected = (1.0 - counts.float() / 4).clamp_min(0)
            torch.testing.assert_close(rollout["next", "beta"].squeeze(-1), expected)
    finally:
        env.close(raise_if_closed=False)


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
