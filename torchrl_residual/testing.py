"""Toy environments for testing the residual transforms without physics.

:class:`PoseLagEnv` is a batched, stateless TorchRL env with the keys of the Panda env
(``docs/design.md``): the commanded end-effector pose is reached with a first-order lag,
``p <- p + lag (p_des - p)``, ``q <- slerp(q, q_des, lag)``, the interest object is rigidly held
(``X_TI = X_TE X_IE^{-1}``), and episodes end at a per-env horizon (truncated) or when the interest object
is within ``goal_tolerance`` of the goal (terminated). All state lives in the tensordict (``ee_pose``,
``step_count`` are declared as state), so it works in ``SerialEnv``/``ParallelEnv`` and with partial resets.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from .geometry import (
    axis_angle_to_quat,
    check_unit_quat,
    pose_compose,
    pose_invert,
    quat_normalize,
    quat_slerp,
)

__all__ = ["TEST_GATES", "PoseLagEnv", "synthetic_demos", "synthetic_promp"]


def _gates():
    from torchrl_residual.transforms import (
        AlwaysOnGate,
        DelayedGate,
        DistanceGate,
        NominalOnlyGate,
        TimeGate,
        VarianceGate,
    )

    return {
        "always": lambda: AlwaysOnGate(),
        "nominal_only": lambda: NominalOnlyGate(),
        "variance": lambda: VarianceGate(0.03),
        "distance": lambda: DistanceGate(0.05),
        "time": lambda: TimeGate(4),
        "delayed": lambda: DelayedGate(3),
    }


#: One factory per gate, with parameters that open and close within short test episodes
#: (variance eps 3 cm, distance 5 cm, time gate T = 4 steps, delayed start at step 3).
TEST_GATES = _gates()


class PoseLagEnv(EnvBase):
    """End-effector pose env with first-order lag, for tests and benchmarks.

    Args:
        batch_size: env batch shape (``()`` or ``(B,)``).
        horizon: episode length in steps, one int or one per env (``[B]``), so that batched envs end
            episodes at different steps.
        lag: fraction of the pose error closed per step, in (0, 1].
        start_low, start_high: box (m) the interest object's start position is drawn from, uniformly.
        grasp: the end-effector pose in the interest frame ``X_IE`` ``[7]`` (identity by default).
        goal_tolerance: the episode terminates when the interest object is that close (m) to the origin;
            ``0`` disables termination.
        workspace: half-width (m) of the position bounds of the action.
        bias: a constant offset (m, ``[3]``) of the position the end-effector settles at from the commanded
            one, ``p <- p + lag (p_des + bias - p)``: a systematic tracking error (like a steady pull on a
            compliant arm) that the nominal does not know about and a residual can correct.
        interest_offset: the interest object's true pose in the observed interest frame ``[7]`` (a grasp
            error; identity by default): reward and termination use ``interest_pose o interest_offset``,
            which no observation shows.
        dtype: float dtype of the observations and action (float64 to exercise ``DoubleToFloat``).
    """

    _batch_locked = True

    def __init__(
        self,
        batch_size: Sequence[int] = (),
        horizon: int | Sequence[int] = 20,
        lag: float = 0.5,
        start_low: Sequence[float] = (-0.05, -0.05, 0.05),
        start_high: Sequence[float] = (0.05, 0.05, 0.10),
        grasp: torch.Tensor | None = None,
        goal_tolerance: float = 0.0,
        workspace: float = 0.5,
        bias: Sequence[float] = (0.0, 0.0, 0.0),
        interest_offset: torch.Tensor | Sequence[float] | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = 0,
    ):
        super().__init__(batch_size=torch.Size(batch_size))
        if not 0.0 < lag <= 1.0:
            raise ValueError(f"PoseLagEnv: lag must be in (0, 1], got {lag}")
        horizon_t = torch.as_tensor(horizon, dtype=torch.int64).expand(self.batch_size).clone()
        if not bool((horizon_t > 0).all()):
            raise ValueError(f"PoseLagEnv: horizon must be positive, got {horizon}")
        self.register_buffer("horizon", horizon_t.unsqueeze(-1))  # [*B, 1]
        grasp = torch.tensor([0.0, 0, 0, 1, 0, 0, 0]) if grasp is None else torch.as_tensor(grasp)
        check_unit_quat(grasp[3:], "PoseLagEnv: grasp")
        self.register_buffer("grasp", grasp.to(dtype))
        self.register_buffer("start_low", torch.as_tensor(start_low, dtype=dtype))
        self.register_buffer("start_high", torch.as_tensor(start_high, dtype=dtype))
        self.register_buffer("bias", torch.as_tensor(bias, dtype=dtype).reshape(3))
        identity = torch.tensor([0.0, 0, 0, 1, 0, 0, 0])
        offset = identity if interest_offset is None else torch.as_tensor(interest_offset)
        if offset.shape != (7,):
            raise ValueError(f"PoseLagEnv: interest_offset must be a pose [7], got {tuple(offset.shape)}")
        check_unit_quat(offset[3:], "PoseLagEnv: interest_offset")
        self.register_buffer("interest_offset", offset.to(dtype))
        self.lag, self.goal_tolerance, self.dtype_ = lag, goal_tolerance, dtype
        self._make_specs(workspace, dtype)
        self.rng = torch.Generator()
        self._set_seed(seed)

    def _make_specs(self, workspace: float, dtype: torch.dtype) -> None:
        B = self.batch_size
        low = torch.tensor([-workspace] * 3 + [-1.0] * 4, dtype=dtype).expand(*B, 7)
        self.action_spec = Bounded(low, -low, shape=(*B, 7), dtype=dtype)
        pose = Unbounded((*B, 7), dtype=dtype)
        step = Bounded(0, torch.iinfo(torch.int64).max, shape=(*B, 1), dtype=torch.int64)
        self.observation_spec = Composite(ee_pose=pose, interest_pose=pose.clone(), step_count=step, shape=B)
        self.state_spec = Composite(ee_pose=pose.clone(), step_count=step.clone(), shape=B)
        self.reward_spec = Unbounded((*B, 1), dtype=dtype)
        flag = Categorical(2, shape=(*B, 1), dtype=torch.bool)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(), shape=B)

    def _interest(self, ee_pose: torch.Tensor) -> torch.Tensor:
        return pose_compose(ee_pose, pose_invert(self.grasp).expand_as(ee_pose))  # X_TI = X_TE X_IE^-1

    def interest_reward(self, interest_pose: torch.Tensor) -> torch.Tensor:
        """The reward ``[*B]`` of true interest poses ``[*B, 7]``: minus the distance to the origin."""
        return -interest_pose[..., :3].norm(dim=-1)

    def _reset(self, tensordict: TensorDictBase | None) -> TensorDictBase:
        B = self.batch_size
        u = torch.rand((*B, 3), generator=self.rng, dtype=self.dtype_)
        interest_p = self.start_low + u * (self.start_high - self.start_low)  # [*B, 3]
        interest = torch.cat([interest_p, torch.tensor([1.0, 0, 0, 0], dtype=self.dtype_).expand(*B, 4)], -1)
        ee_pose = pose_compose(interest, self.grasp.expand_as(interest))  # X_TE = X_TI X_IE
        false = torch.zeros((*B, 1), dtype=torch.bool)
        return TensorDict(
            ee_pose=ee_pose,
            interest_pose=self._interest(ee_pose),
            step_count=torch.zeros((*B, 1), dtype=torch.int64),
            done=false,
            terminated=false.clone(),
            truncated=false.clone(),
            batch_size=B,
        )

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        ee_pose = tensordict.get("ee_pose")  # [*B, 7]
        target = tensordict.get("action").to(ee_pose.dtype)  # [*B, 7]
        pos = ee_pose[..., :3] + self.lag * (target[..., :3] + self.bias - ee_pose[..., :3])
        quat = quat_slerp(ee_pose[..., 3:], quat_normalize(target[..., 3:]), self.lag)
        ee_pose = torch.cat([pos, quat], -1)
        interest = self._interest(ee_pose)
        step_count = tensordict.get("step_count") + 1
        reward = self.interest_reward(pose_compose(interest, self.interest_offset.expand_as(interest)))
        dist = -reward.unsqueeze(-1)  # [*B, 1]
        terminated = dist < self.goal_tolerance
        truncated = step_count >= self.horizon
        return TensorDict(
            ee_pose=ee_pose,
            interest_pose=interest,
            step_count=step_count,
            reward=-dist,
            done=terminated | truncated,
            terminated=terminated,
            truncated=truncated,
            batch_size=self.batch_size,
        )

    def _set_seed(self, seed: int | None) -> None:
        if seed is not None:
            self.rng.manual_seed(int(seed))


def synthetic_demos(
    num_demos: int = 8,
    length: int = 60,
    seed: int = 0,
    start_low=(-0.05, -0.05, 0.05),
    start_high=(0.05, 0.05, 0.10),
) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Insertion-like demonstrations in the target frame: positions ``[H, 3]`` from a start drawn in the
    box to the origin (a smooth approach that converges, so the spread shrinks towards the goal), and
    quaternions ``[H, 4]`` turning by a few degrees about z. float64."""
    gen = torch.Generator().manual_seed(seed)
    low, high = torch.tensor(start_low, dtype=torch.float64), torch.tensor(start_high, dtype=torch.float64)
    z = torch.linspace(0.0, 1.0, length, dtype=torch.float64).unsqueeze(-1)  # [H, 1]
    blend = 0.5 * (1.0 + torch.cos(torch.pi * z))  # 1 -> 0, smooth
    positions, quaternions = [], []
    for _ in range(num_demos):
        start = low + torch.rand(3, generator=gen, dtype=torch.float64) * (high - low)  # [3]
        positions.append(blend * start)  # [H, 3]
        angle = 0.1 * (1.0 - blend) + 0.02 * torch.rand(1, generator=gen, dtype=torch.float64)  # [H, 1]
        quaternions.append(axis_angle_to_quat(angle * torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)))
    return positions, quaternions


def synthetic_promp(num_basis: int = 8, **kwargs):
    """``(ProMP, OrientationMean)`` fitted to :func:`synthetic_demos` with the project's ProMP API."""
    from .promp import OrientationMean, ProMP

    positions, quaternions = synthetic_demos(**kwargs)
    return ProMP.fit(positions, num_basis=num_basis), OrientationMean.fit(quaternions)
