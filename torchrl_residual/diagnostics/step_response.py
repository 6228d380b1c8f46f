"""Step response of the residual env: how much of a set-point step the pose shows k policy steps later.

The directional learner's gains are ``G = L / response`` with ``response`` the per-axis fraction of a
set-point change seen ``lead`` steps later (``agent.target.response``). This tool measures it: from step
``t0`` on, the residual holds ``±u`` on one axis (the always-on gate, so the set-point moves by
``u * max_delta`` on that axis); the episode from the same seeded start with the zero residual is the
reference (the env is deterministic), and

.. math::
    r_i(k) = \\frac{x_i(t_0 + k) - x^0_i(t_0 + k)}{u\\, \\Delta_{max,i}},

averaged over the starts and both signs, for the position axes and the rotation-vector axes.

    python -m torchrl_residual.diagnostics.step_response --lead 5 [--t0 15] [--starts 3] [overrides]

prints one JSON line: ``response`` (the lead's row, what ``agent.target.response`` takes) and the curve.
"""

from __future__ import annotations

import argparse
import os

import torch
from tensordict.nn import TensorDictModule
from torch import nn

from torchrl_residual.argtypes import at_least
from torchrl_residual.geometry import quat_difference

__all__ = ["step_response", "step_rollouts", "step_curve", "add_step_arguments", "response_env", "main"]


class _Step(nn.Module):
    """The residual ``u e_axis`` from the episode's step ``t0`` on, 0 before (reads ``step_count``)."""

    def __init__(self, axis: int | None, u: float, t0: int):
        super().__init__()
        self.axis, self.u, self.t0 = axis, u, t0

    def forward(self, observation: torch.Tensor, step_count: torch.Tensor) -> torch.Tensor:
        action = torch.zeros((*observation.shape[:-1], 6))
        if self.axis is not None:
            action[..., self.axis] = torch.where(step_count[..., 0] >= self.t0, self.u, 0.0)
        return action


def _pose_path(rollout) -> torch.Tensor:
    """The end-effector's position and rotation vector relative to its first orientation ``[T, 6]``."""
    ee = rollout["next", "ee_pose"]  # [T, 7]
    rotation = quat_difference(ee[:, 3:], ee[:1, 3:].expand_as(ee[:, 3:]))  # [T, 3]
    return torch.cat([ee[:, :3], rotation], -1)


def step_rollouts(env, seeds, t0: int = 15, u: float = 0.5, horizon: int = 25) -> tuple[int, dict]:
    """The rollouts the step response is measured from: from each seeded start, the zero residual (key
    ``(seed, None, 0.0)``) and ``±u`` on each axis from step ``t0`` on (``(seed, axis, sign)``), each
    ``t0 + horizon`` steps; returns the horizon, cut where the episode ends, and the rollouts."""
    from torchrl_residual.training.evaluation import episode_limit

    horizon = min(horizon, episode_limit(env) - t0)
    if horizon < 2:
        raise ValueError(f"t0: the step at {t0} leaves no steps before the episode's end")
    rollouts = {}
    for seed in seeds:
        for axis, sign in [(None, 0.0)] + [(a, s) for s in (1.0, -1.0) for a in range(6)]:
            step = TensorDictModule(_Step(axis, sign * u, t0), ["observation", "step_count"], ["action"])
            env.set_seed(seed)
            rollouts[seed, axis, sign] = env.rollout(t0 + horizon, step, break_when_any_done=False)
    return horizon, rollouts


def step_curve(rollouts: dict, max_delta: torch.Tensor, t0: int, u: float, horizon: int) -> torch.Tensor:
    """The mean response ``[horizon, 6]`` of :func:`step_rollouts`' rollouts: row ``k`` is the fraction of
    the set-point step on each axis that the pose shows ``k`` steps after it."""
    curves = []
    for seed in dict.fromkeys(seed for seed, _, _ in rollouts):
        base = _pose_path(rollouts[seed, None, 0.0])  # [T, 6]
        for sign in (1.0, -1.0):
            curve = torch.zeros(horizon, 6)
            for axis in range(6):
                moved = _pose_path(rollouts[seed, axis, sign])
                # the pose after step t0 + k - 1 is the k-th after the step: k = 0 is the step's own start
                curve[1:, axis] = (moved - base)[t0 : t0 + horizon - 1, axis] / (sign * u * max_delta[axis])
            curves.append(curve)
    return torch.stack(curves).mean(0)


def step_response(env, max_delta: torch.Tensor, seeds, t0: int = 15, u: float = 0.5, horizon: int = 25):
    """The mean response ``[horizon, 6]`` of ``env`` (a residual env with the always-on gate): row ``k``
    is the fraction of a set-point step on each axis that the pose shows ``k`` steps after it. The horizon
    is cut where the episode ends."""
    horizon, rollouts = step_rollouts(env, seeds, t0, u, horizon)
    return step_curve(rollouts, max_delta, t0, u, horizon)


def add_step_arguments(parser: argparse.ArgumentParser, t0: int = 15, starts: int = 3) -> None:
    """The step's arguments (``--t0``, ``--starts``, ``--u``) and the Hydra overrides."""
    parser.add_argument("--t0", type=at_least(0), default=t0, help="the step the set-point steps at")
    parser.add_argument("--starts", type=at_least(1), default=starts, help="seeded starts 3000, 3001, ...")
    parser.add_argument("--u", type=float, default=0.5, help="the step, in units of the residual range")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of conf/config.yaml")


def response_env(args: argparse.Namespace, parser: argparse.ArgumentParser):
    """The validated config, the residual env with the always-on gate (seed 3000) and the residual's range
    ``[6]`` for the parsed :func:`add_step_arguments`; usage errors go to ``parser``."""
    if not 0 < args.u <= 1:
        parser.error(f"--u: expected a step in (0, 1], got {args.u}")
    from hydra import compose, initialize_config_dir

    from torchrl_residual.training.envs import fit_nominal, make_training_env, residual_range
    from torchrl_residual.training.validation import validate_config

    conf = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..", "conf"))
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("config", overrides=["logger=none", "adaptation=always", *args.overrides])
    try:
        cfg = validate_config(cfg)
    except ValueError as err:
        parser.error(str(err))
    torch.set_num_threads(cfg.num_threads)
    return cfg, make_training_env(cfg, fit_nominal(cfg), seed=3000), residual_range(cfg.residual)


def main(argv: list[str] | None = None) -> dict:
    import json

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lead", type=at_least(0), default=5, help="the row printed as 'response'")
    add_step_arguments(parser)
    args = parser.parse_args(argv)
    _, env, max_delta = response_env(args, parser)
    with torch.no_grad():
        try:
            curve = step_response(env, max_delta, range(3000, 3000 + args.starts), args.t0, args.u)
        except ValueError as err:
            parser.error(str(err))
    if args.lead >= curve.shape[0]:
        parser.error(
            f"--lead: expected < {curve.shape[0]} (the steps after t0 in an episode), got {args.lead}"
        )
    out = {
        "lead": args.lead,
        "response": [round(v, 3) for v in curve[args.lead].tolist()],
        "curve": [[round(v, 3) for v in row] for row in curve.tolist()],
    }
    print(json.dumps(out))
    env.close(raise_if_closed=False)
    return out


if __name__ == "__main__":
    from torchrl_residual.envs import headless_rendering

    headless_rendering()  # before dm_control is imported
    main()
