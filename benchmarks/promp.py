"""Benchmark: condition a ProMP on a batch of start positions and evaluate mean and std on a phase grid.

Synthetic demonstrations (5 demos, D = 3, N = 10), float64, one torch thread. Prints one JSON line with the
median wall time over many repeats after a warm-up, in milliseconds, for the whole step and for its parts:

- ``condition_ms``, ``mean_ms``, ``std_ms``: the three calls of the step;
- ``condition_per_env_cov_ms``: conditioning with one observation covariance per env (``[B, D, D]``),
  which stores ``B`` conditioned weight covariances instead of one shared ``[DN, DN]``;
- ``std_from_full_cov_ms``: the std read off the diagonal of the full marginal covariance
  ``[B, T, D, D]`` instead of the per-dimension blocks that :meth:`ProMP.var` uses.

    .venv/bin/python benchmarks/promp.py [--repeats 500] [--batch 64] [--phases 100]
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import time
from collections.abc import Callable

import torch

from torchrl_residual.promp import ProMP


def synthetic_demos(num: int = 5, length: int = 150, seed: int = 0) -> list[torch.Tensor]:
    """Insertion-like demos [H, 3]: starts spread by ~3 cm, converging on the goal."""
    g = torch.Generator().manual_seed(seed)
    z = torch.linspace(0, 1, length, dtype=torch.float64)[:, None]
    blend = 1 - (3 * z**2 - 2 * z**3)
    out = []
    for _ in range(num):
        start = torch.tensor([0.1, 0.05, 0.2], dtype=torch.float64)
        start = start + 0.03 * torch.randn(3, generator=g).double()
        bump = 0.01 * torch.randn(3, generator=g).double() * torch.sin(math.pi * z)
        out.append(start * blend + bump + 5e-4 * torch.randn(length, 3, generator=g).double())
    return out


def timings_ms(fn: Callable[[], object], repeats: int, warmup: int) -> list[float]:
    """Sorted wall times of ``fn()`` in milliseconds, after ``warmup`` untimed calls."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return sorted(1e3 * t for t in times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=500)
    parser.add_argument("--warmup", type=int, default=50)
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--phases", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(1)

    promp = ProMP.fit(synthetic_demos(), num_basis=10)
    g = torch.Generator().manual_seed(1)
    noise = 0.02 * torch.randn(args.batch, 3, generator=g, dtype=torch.float64)
    starts = promp.mean(0.0)[0] + noise  # [B, 3]
    cov_y = 1e-6 * torch.eye(3, dtype=torch.float64)  # [3, 3], shared by the batch
    cov_y_per_env = cov_y.expand(args.batch, 3, 3).clone()  # [B, 3, 3]
    z = torch.linspace(0, 1, args.phases, dtype=torch.float64)  # [T]
    cond = promp.condition(0.0, starts, cov_y)

    def step() -> tuple[torch.Tensor, torch.Tensor]:
        conditioned = promp.condition(0.0, starts, cov_y)
        return conditioned.mean(z), conditioned.std(z)  # [B, T, 3] each

    mean, std = step()
    assert mean.shape == (args.batch, args.phases, 3) and std.shape == mean.shape
    full_cov_std = cond.cov(z).diagonal(dim1=-2, dim2=-1).clamp_min(0.0).sqrt()  # [B, T, 3]
    assert torch.allclose(full_cov_std, cond.std(z), rtol=1e-12, atol=1e-15)

    parts = {
        "condition_ms": lambda: promp.condition(0.0, starts, cov_y),
        "mean_ms": lambda: cond.mean(z),
        "std_ms": lambda: cond.std(z),
        "condition_per_env_cov_ms": lambda: promp.condition(0.0, starts, cov_y_per_env),
        "std_from_full_cov_ms": lambda: cond.cov(z).diagonal(dim1=-2, dim2=-1).clamp_min(0.0).sqrt(),
    }
    times_ms = timings_ms(step, args.repeats, args.warmup)
    medians = {
        name: round(statistics.median(timings_ms(fn, args.repeats, args.warmup)), 4)
        for name, fn in parts.items()
    }
    print(
        json.dumps(
            {
                "benchmark": "promp_condition_mean_std",
                "batch": args.batch,
                "phases": args.phases,
                "dim": 3,
                "num_basis": 10,
                "dtype": "float64",
                "threads": torch.get_num_threads(),
                "repeats": args.repeats,
                "median_ms": round(statistics.median(times_ms), 4),
                "p10_ms": round(times_ms[len(times_ms) // 10], 4),
                "p90_ms": round(times_ms[9 * len(times_ms) // 10], 4),
                **medians,
                "target_ms": 2.0,
                "torch": torch.__version__,
                "cpu": platform.processor() or platform.machine(),
            }
        )
    )


if __name__ == "__main__":
    main()
