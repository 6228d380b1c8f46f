"""Command line for the scripted human demonstrator: record demonstrations into an ``.npz`` data set.

Usage:
``python -m torchrl_residual.demos.record --out demos.npz [--task screw] [--num-demos 5] [--seed 0]``
``--task`` takes the start region of a task of :data:`torchrl_residual.envs.scene.tasks.TASKS` (it needs the
simulator install); without it the default region. Each shipped set ``torchrl_residual/demos/data/<task>.npz``
(the default task's is ``default.npz``) is ``--task <task> --num-demos 5 --seed 0``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from torchrl_residual.argtypes import at_least
from torchrl_residual.demos.dataset import save_demonstrations
from torchrl_residual.demos.demonstrator import record_demonstrations


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m torchrl_residual.demos.record",
        description="Record scripted human demonstrations of the red shape in the target frame (npz).",
    )
    parser.add_argument("--out", required=True, help="output .npz file")
    parser.add_argument(
        "--num-demos", type=at_least(2), default=5, help="number of demonstrations (default 5)"
    )
    parser.add_argument("--seed", type=at_least(0), default=0, help="random seed (default 0)")
    parser.add_argument(
        "--task", default=None, help="a task's start region (envs.scene.tasks.TASKS); default: the default"
    )
    args = parser.parse_args(argv)
    if not args.out.lower().endswith(".npz"):
        parser.error(f"--out must end in .npz, got {args.out}")
    region = None
    if args.task is not None:
        from torchrl_residual.envs.scene.tasks import get_task

        try:
            region = get_task(args.task, "--task").start_region
        except ValueError as err:
            parser.error(str(err))
    demos = record_demonstrations(args.num_demos, seed=args.seed, region=region)
    path = save_demonstrations(demos, args.out)
    lengths = [d.num_samples for d in demos]
    task = f", task {args.task}" if args.task else ""
    durations = [d.duration for d in demos]
    print(
        f"recorded {len(demos)} demonstrations (seed {args.seed}{task}), lengths {lengths} samples "
        f"({min(durations):.2f}-{max(durations):.2f} s) -> {path}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
