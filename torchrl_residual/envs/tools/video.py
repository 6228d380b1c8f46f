"""Episode video and snapshot strip of the Ubongo insertion, like the paper's Fig. 4/5.

``python -m torchrl_residual.envs.tools.video --out episode.mp4 [--strip strip.png] [--policy nominal|zero]
[--task T]`` renders one episode of a task (default: the default env) headless (``MUJOCO_GL=egl``): one frame
per 10 Hz policy step (plus the start), written as an MP4 at 10 frames per second (real time) with
imageio/ffmpeg, and optionally a strip of 5 frames evenly spaced over the episode. Policies: ``nominal``
follows the conditioned ProMP mean (the paper's nominal-only baseline,
:mod:`torchrl_residual.envs.tools.nominal_check`); ``zero`` commands the start pose throughout (no motion),
which shows what the controller alone does with the unmodelled block mass.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from torchrl_residual.argtypes import at_least
from torchrl_residual.envs import headless_rendering
from torchrl_residual.envs.robot.gains import GAIN_PRESETS

__all__ = ["record_episode", "save_strip", "main"]


def record_episode(
    env, policy: str = "nominal", nominal_steps: int = 80, height: int = 480, width: int = 640, demos=None
):
    """Run one episode and return ``(frames uint8 [F, H, W, 3], outcome dict)``; ``F`` = steps + 1."""
    frames: list[torch.Tensor] = []

    def grab(e):
        frames.append(e.render(height=height, width=width))

    if policy == "nominal":
        from torchrl_residual.envs.tools.nominal_check import NominalPlanner, run_episode

        planner = NominalPlanner.from_demonstrations(
            demos, grasp=env.grasp_pose, max_steps=env.config.max_steps, nominal_steps=nominal_steps
        )
        outcome = run_episode(env, planner, on_step=grab)
    elif policy == "zero":
        from torchrl_residual.envs.tools.nominal_check import run_episode

        class _Hold:  # the start pose at every step
            def plan(self, start_position):
                return env_start.expand(env.config.max_steps, 7)

        env_start = None

        def grab_and_remember(e):
            nonlocal env_start
            if env_start is None:
                env_start = torch.as_tensor(e.task._observe_ee_pose(e.physics), dtype=torch.float32)
            grab(e)

        outcome = run_episode(env, _Hold(), on_step=grab_and_remember)
    else:
        raise ValueError(f"policy: expected 'nominal' or 'zero', got {policy!r}")
    return torch.stack(frames).numpy(), outcome


def save_strip(frames: np.ndarray, path: str | Path, num: int = 5, dt: float = 0.1, title: str | None = None):
    """Save ``num`` frames evenly spaced over ``frames [F, H, W, 3]`` side by side, labelled with time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if num < 1:
        raise ValueError(f"num: must be a positive integer, got {num}")
    idx = np.linspace(0, len(frames) - 1, num).round().astype(int)
    h, w = frames.shape[1:3]
    fig, axes = plt.subplots(1, num, figsize=(3.2 * num, 3.2 * h / w + 0.5), squeeze=False)
    for ax, i in zip(axes[0], idx):
        ax.imshow(frames[i])
        ax.set_title(f"t = {i * dt:.1f} s", fontsize=11)
        ax.axis("off")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return idx


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, help="output MP4 path")
    parser.add_argument("--strip", default=None, help="optional PNG path for a 5-frame snapshot strip")
    parser.add_argument("--policy", default="nominal", choices=["nominal", "zero"])
    parser.add_argument("--gains", default="low", choices=list(GAIN_PRESETS), help="impedance gains preset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--height", type=at_least(16), default=480)
    parser.add_argument("--width", type=at_least(16), default=640)
    parser.add_argument("--nominal-steps", type=at_least(2), default=80)
    parser.add_argument("--demos", default=None, help="demonstrations for the nominal (default: the task's)")
    parser.add_argument("--task", default=None, help="a task (envs.scene.tasks.TASKS; default: the default)")
    args = parser.parse_args(argv)
    if args.task is not None:
        from torchrl_residual.envs.scene.tasks import TASKS, task_demonstrations

        if args.task not in TASKS:
            parser.error(f"--task: unknown task {args.task!r}; known tasks: {sorted(TASKS)}")
        if args.demos is None:
            args.demos = task_demonstrations(args.task)
    torch.set_num_threads(1)
    import imageio.v2 as imageio

    from torchrl_residual.envs.env import make_env

    env = make_env(seed=args.seed, gains=args.gains, task=args.task)
    frames, outcome = record_episode(
        env, args.policy, args.nominal_steps, args.height, args.width, demos=args.demos
    )
    env.close()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    imageio.mimwrite(args.out, list(frames), fps=10, macro_block_size=1)
    summary = {
        "video": str(args.out),
        "frames": len(frames),
        "policy": args.policy,
        "gains": args.gains,
        "task": args.task,
        **outcome,
    }
    if args.strip:
        result = "inserted" if outcome["success"] else "not inserted"
        title = f"{args.task + ': ' if args.task else ''}{args.policy} policy, {args.gains} gains: {result}"
        save_strip(frames, args.strip, title=title)
        summary["strip"] = str(args.strip)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    headless_rendering()
    main()
