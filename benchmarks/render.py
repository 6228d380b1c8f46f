"""Benchmark: one rendered frame of the Ubongo scene (the final video's camera and size) by shadow-map size.

On a machine without a GPU, EGL renders in software and the shadow map's pass is most of a frame; its size
is the scene's ``visual.quality.shadowsize`` (``envs/scene/board.py``). Each size gets a fresh env (the GL
context is made at the first frame, with the model's quality settings of that moment).

    .venv/bin/python benchmarks/render.py [--sizes 4096 2048 1024 0] [--frames 20] [--height 240 --width 320]
"""

from __future__ import annotations

import argparse
import statistics
import time

from torchrl_residual.envs import headless_rendering


def frame_ms(shadowsize: int, frames: int, height: int, width: int) -> tuple[float, int]:
    """Median milliseconds of a frame, and the scene's own shadow-map size."""
    from torchrl_residual.envs import make_env  # after headless_rendering(): dm_control reads MUJOCO_GL

    env = make_env(seed=0)
    env.reset()
    physics = env.composer_env.physics
    scene_size = int(physics.model.vis.quality.shadowsize)
    physics.model.vis.quality.shadowsize = shadowsize
    camera = env.render_kwargs["camera_id"]
    physics.render(height=height, width=width, camera_id=camera)  # the context, at this size
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        physics.render(height=height, width=width, camera_id=camera)
        times.append(time.perf_counter() - t0)
    env.close()
    return 1e3 * statistics.median(times), scene_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[4096, 2048, 1024, 0])
    parser.add_argument("--frames", type=int, default=20)
    parser.add_argument("--height", type=int, default=240)
    parser.add_argument("--width", type=int, default=320)
    args = parser.parse_args()
    if args.frames < 1 or any(s < 0 for s in args.sizes):
        parser.error("--frames: at least 1; --sizes: non-negative (0: no shadows)")
    headless_rendering()
    print(f"one frame at {args.width} x {args.height}, median of {args.frames}")
    for size in args.sizes:
        ms, scene_size = frame_ms(size, args.frames, args.height, args.width)
        mark = "  (the scene's)" if size == scene_size else ""
        print(f"  shadowsize {size:5d}: {ms:6.1f} ms{mark}")


if __name__ == "__main__":
    main()
