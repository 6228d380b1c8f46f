"""The nominal-only baseline of the paper (Sec. IV-B): follow the conditioned ProMP mean with the controller.

``python -m torchrl_residual.envs.tools.nominal_check --episodes 50 [--gains low|high] [--seed 0] [--task T]``
fits the ProMP (Sec. III-B) on the task's demonstrations' positions and the orientation mean (Sec. III-D) on
their quaternions, conditions it on each episode's observed start position, maps the interest-object pose to
the end-effector with the *assumed* grasp (``X_TE = X_TI X_IE``) and sends it as the env's action. It prints
one JSON line: the success rate and the mean final position (mm) and orientation (deg) errors of the red
shape's true pose.
The paper's point: the low-gain nominal fails, a stiff controller following the same nominal
succeeds, so the geometry is solvable and the low-gain tracking is what fails.

Phase: action ``t`` (``t = 0 .. max_steps - 1``, the ``step_count`` it is taken at) targets the nominal at
``z = min(t / nominal_steps, 1)`` (as ``transforms.ProMPNominal``):
the nominal arrives after ``nominal_steps`` policy steps and then holds the goal.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from torchrl_residual import geometry as geo
from torchrl_residual.argtypes import at_least, json_object
from torchrl_residual.envs import headless_rendering
from torchrl_residual.envs.robot.gains import GAIN_PRESETS

__all__ = ["NominalPlanner", "run_nominal_check", "main"]


class NominalPlanner:
    """End-effector targets in T from the demonstrations' ProMP, conditioned on a start (paper Sec. III-B/D).

    Args:
        promp: a fitted :class:`~torchrl_residual.promp.ProMP` over the interest object's position in T.
        orientation: the fitted :class:`~torchrl_residual.promp.OrientationMean`.
        grasp: the assumed grasp ``X_IE`` ``[7]``.
        max_steps: policy steps per episode.
        nominal_steps: policy steps the nominal takes to reach the goal (phase 1), then it holds.
        start_std: standard deviation (metres) of the conditioning observation of the start position.
    """

    def __init__(
        self,
        promp,
        orientation,
        grasp: torch.Tensor,
        max_steps: int = 100,
        nominal_steps: int = 80,
        start_std: float = 1e-3,
    ):
        if nominal_steps < 1:
            raise ValueError(f"nominal_steps: must be a positive integer, got {nominal_steps}")
        if max_steps < 1:
            raise ValueError(f"max_steps: must be a positive integer, got {max_steps}")
        if not start_std > 0:
            raise ValueError(f"start_std: must be positive, got {start_std}")
        self.promp, self.orientation = promp, orientation
        self.grasp = torch.as_tensor(grasp, dtype=torch.float64)
        self.max_steps, self.nominal_steps, self.start_std = (
            int(max_steps),
            int(nominal_steps),
            float(start_std),
        )

    @classmethod
    def from_demonstrations(cls, path=None, num_basis: int = 10, **kwargs) -> NominalPlanner:
        """Fit on a demonstration set (default: the shipped ``DEFAULT_DEMOS``)."""
        from torchrl_residual.demos import DEFAULT_DEMOS, load_demonstrations
        from torchrl_residual.promp import OrientationMean, ProMP

        demos = load_demonstrations(DEFAULT_DEMOS if path is None else path)
        promp = ProMP.fit([d.position for d in demos], num_basis=num_basis)
        orientation = OrientationMean.fit([d.quaternion for d in demos])
        return cls(promp, orientation, **kwargs)

    def phases(self) -> torch.Tensor:
        """Phase targeted by each action, ``[max_steps]``."""
        steps = torch.arange(self.max_steps, dtype=torch.float64)
        return (steps / self.nominal_steps).clamp(max=1.0)

    def plan(self, start_position: torch.Tensor) -> torch.Tensor:
        """End-effector targets in T for every action of an episode: ``[*B, 3] -> [*B, max_steps, 7]``."""
        y = torch.as_tensor(start_position, dtype=torch.float64)  # [*B, 3]
        z = self.phases()  # [T]
        cov_y = torch.eye(3, dtype=torch.float64) * self.start_std**2
        position = self.promp.condition(0.0, y=y, cov_y=cov_y).mean(z)  # [*B, T, 3]
        quat = geo.quat_normalize(self.orientation.orientation(z).to(torch.float64))  # [T, 4]
        pose = torch.cat([position, quat.expand(*position.shape[:-1], 4)], -1)  # [*B, T, 7]
        from torchrl_residual.promp import interest_to_end_effector

        return interest_to_end_effector(pose, self.grasp)  # [*B, T, 7]


def run_episode(env, planner: NominalPlanner, on_step=None) -> dict:
    """One episode following the nominal; ``on_step(env)`` is called after the reset and after each step.

    Returns the outcome: ``success``, ``steps``, the true final pose errors (mm, deg), ``unstable``.
    """
    td = env.reset()
    if on_step is not None:
        on_step(env)
    plan = planner.plan(td["interest_pose"][:3]).to(torch.float32)  # [T, 7]
    steps, final = 0, td
    for t in range(env.config.max_steps):
        td.set("action", plan[t])
        td = env.step(td)
        final = td["next"]
        steps = t + 1
        if on_step is not None:
            on_step(env)
        if bool(final["done"]):
            break
        td = td["next"].clone()
    true_pose = torch.as_tensor(env.task.true_interest_pose, dtype=torch.float64)
    goal = env.goal_pose.to(torch.float64)
    return {
        "success": bool(final["success"]),
        "unstable": bool(final["unstable"]),
        "steps": steps,
        "position_error_mm": float((true_pose[:3] - goal[:3]).norm()) * 1e3,
        "orientation_error_deg": float(torch.rad2deg(geo.quat_angle(true_pose[3:], goal[3:]))),
    }


def run_nominal_check(
    episodes: int = 50,
    gains: str = "low",
    seed: int = 0,
    nominal_steps: int = 80,
    demos: str | Path | None = None,
    num_basis: int = 10,
    task: str | None = None,
    **overrides,
) -> dict:
    """Run ``episodes`` nominal-only episodes and summarise them (one dict, the CLI's JSON line).

    ``task``: a name in :data:`~torchrl_residual.envs.scene.tasks.TASKS` (its scene, start region and, when
    ``demos`` is ``None``, its demonstrations); ``None``: the default env and the shipped default set."""
    from torchrl_residual.envs.env import make_env

    if episodes < 1:
        raise ValueError(f"episodes: must be a positive integer, got {episodes}")
    if task is not None and demos is None:
        from torchrl_residual.envs.scene.tasks import task_demonstrations

        demos = task_demonstrations(task)
    env = make_env(seed=seed, gains=gains, task=task, **overrides)
    planner = NominalPlanner.from_demonstrations(
        demos,
        num_basis=num_basis,
        grasp=env.grasp_pose,
        max_steps=env.config.max_steps,
        nominal_steps=nominal_steps,
    )
    start = time.perf_counter()
    results = [run_episode(env, planner) for _ in range(episodes)]
    wall = time.perf_counter() - start
    env.close()
    n = len(results)
    return {
        "task": task,
        "episodes": n,
        "gains": gains,
        "seed": seed,
        "nominal_steps": nominal_steps,
        "success_rate": sum(r["success"] for r in results) / n,
        "final_position_error_mm": sum(r["position_error_mm"] for r in results) / n,
        "final_orientation_error_deg": sum(r["orientation_error_deg"] for r in results) / n,
        "mean_steps": sum(r["steps"] for r in results) / n,
        "unstable": sum(r["unstable"] for r in results),
        "seconds_per_episode": wall / n,
    }


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=at_least(1), default=50)
    parser.add_argument("--gains", default="low", choices=list(GAIN_PRESETS), help="impedance gains preset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--nominal-steps", type=at_least(2), default=80, help="policy steps until the nominal's phase is 1"
    )
    parser.add_argument(
        "--demos", default=None, help="demonstrations (.npz or directory of .csv); default shipped"
    )
    parser.add_argument("--num-basis", type=at_least(1), default=10)
    parser.add_argument("--task", default=None, help="a task (envs.scene.tasks.TASKS; default: the default)")
    parser.add_argument(
        "--config",
        type=json_object,
        default={},
        help='JSON env-config overrides, e.g. \'{"scene": {"friction": 0.7}}\'',
    )
    args = parser.parse_args(argv)
    if args.task is not None:
        from torchrl_residual.envs.scene.tasks import TASKS

        if args.task not in TASKS:
            parser.error(f"--task: unknown task {args.task!r}; known tasks: {sorted(TASKS)}")
    torch.set_num_threads(1)
    overrides = args.config
    summary = run_nominal_check(
        args.episodes, args.gains, args.seed, args.nominal_steps, args.demos, args.num_basis, args.task,
        **overrides,
    )
    if overrides:
        summary["config"] = overrides
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    headless_rendering()
    main()
