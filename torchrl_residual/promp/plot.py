"""Figure 3 of the paper: demonstrations, the learned ProMP and the ProMP conditioned on a new start.

Demonstrations in grey, the learned ProMP (mean and two-standard-deviation band) in orange, the ProMP
conditioned on a new start at ``z = 0`` in blue, the conditioning point as a red cross and the goal (the
mean at ``z = 1``) as a green square; one panel per axis against the phase and a 3-D path panel.

    python -m torchrl_residual.promp.plot DEMOS --out promp.png [--num-basis 10] [--seed 0]

The new start is drawn from the ProMP's own ``z = 0`` distribution with a fixed seed (so it is not one of
the demonstrations). Prints the output path and a one-line JSON summary.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_residual.argtypes import at_least, existing_file, positive_float  # noqa: E402
from torchrl_residual.promp.promp import ProMP  # noqa: E402

__all__ = ["plot_promp", "sample_start", "main"]

GREY, ORANGE, BLUE = "0.6", "tab:orange", "tab:blue"
AXES = ("x", "y", "z")


def sample_start(promp: ProMP, seed: int = 0, max_sigma: float = 2.0) -> torch.Tensor:
    """A start position ``[D]`` drawn from the ProMP's marginal at ``z = 0`` with a fixed seed.

    Draws are repeated until one lies within ``max_sigma`` Mahalanobis units of the mean, so the new start is
    inside the demonstrated distribution (the paper generalises to such starts only, Sec. III-D).

    Examples:
        >>> z = torch.linspace(0, 1, 60, dtype=torch.float64)[:, None]
        >>> promp = ProMP.fit([(0.03 * k + 0.1) * (1 - z).expand(60, 3) for k in range(4)], num_basis=6)
        >>> sample_start(promp, seed=0).shape
        torch.Size([3])
    """
    g = torch.Generator().manual_seed(seed)
    mean, cov = promp.mean(0.0)[0], promp.cov(0.0)[0]  # [D], [D, D]
    evals, evecs = torch.linalg.eigh(cov)
    eps = torch.randn(1000, promp.dim, generator=g, dtype=promp.dtype)  # [K, D] whitened draws
    inside = eps.norm(dim=-1) <= max_sigma
    eps = eps[inside.nonzero()[0, 0]] if inside.any() else eps[0] * max_sigma / eps[0].norm()
    return mean + evecs @ (evals.clamp_min(0).sqrt() * eps)


def plot_promp(
    trajectories: Sequence[torch.Tensor],
    promp: ProMP,
    conditioned: ProMP,
    start: torch.Tensor,
    out: str | Path | None = None,
    num_phases: int = 200,
    scale: float = 1e3,
    unit: str = "mm",
) -> plt.Figure:
    """Draw Fig. 3: one panel per axis against the phase, plus the 3-D path (for ``D = 3``).

    Args:
        trajectories: demonstrations ``[H_i, D]`` (each drawn at phases ``linspace(0, 1, H_i)``).
        promp: the learned, unbatched ProMP.
        conditioned: ``promp`` conditioned on ``start`` at ``z = 0`` (unbatched).
        start: the conditioning point ``[D]``.
        out: where to save the figure (PNG by suffix); not saved if ``None``.
        scale, unit: positions are drawn times ``scale`` in ``unit`` (metres to millimetres by default).

    Returns:
        The figure, saved to ``out`` when given; the caller closes it (``plt.close(fig)``).

    Raises:
        ValueError: a batched ProMP, or ``start`` not of shape ``[D]``.

    Examples:
        >>> z = torch.linspace(0, 1, 60, dtype=torch.float64)[:, None]  # [H, 1]
        >>> demos = [(0.03 * k + 0.1) * (1 - z).expand(60, 3) for k in range(4)]  # [H, 3] each, metres
        >>> promp = ProMP.fit(demos, num_basis=6)
        >>> start = sample_start(promp, seed=0)  # [3]
        >>> fig = plot_promp(demos, promp, promp.condition(0.0, start, 1e-6), start)
        >>> len(fig.axes)  # x, y, z against the phase, and the 3-D path
        4
        >>> plt.close(fig)
    """
    if promp.batch_shape or conditioned.batch_shape:
        raise ValueError("promp, conditioned: expected unbatched ProMPs")
    start = torch.as_tensor(start, dtype=promp.dtype).reshape(-1)
    if start.shape != (promp.dim,):
        raise ValueError(f"start: expected shape [{promp.dim}], got {tuple(start.shape)}")
    dim = promp.dim
    z = torch.linspace(0, 1, num_phases, dtype=promp.dtype)
    mean, std = promp.mean(z) * scale, promp.std(z) * scale  # [T, D]
    cmean, cstd = conditioned.mean(z) * scale, conditioned.std(z) * scale  # [T, D]
    goal = promp.mean(1.0)[0] * scale  # [D]
    start_s = start * scale
    demos = [torch.as_tensor(t, dtype=promp.dtype) * scale for t in trajectories]

    panels = dim + (1 if dim == 3 else 0)
    cols = 2 if panels > 1 else 1
    rows = (panels + cols - 1) // cols
    fig = plt.figure(figsize=(5.0 * cols, 3.6 * rows), constrained_layout=True)
    for d in range(dim):
        ax = fig.add_subplot(rows, cols, d + 1)
        for i, demo in enumerate(demos):
            zd = torch.linspace(0, 1, demo.shape[0])
            ax.plot(zd, demo[:, d], color=GREY, lw=1.0, label="demonstrations" if i == 0 else None)
        for m, s, color, label in ((mean, std, ORANGE, "ProMP"), (cmean, cstd, BLUE, "conditioned")):
            ax.fill_between(z, m[:, d] - 2 * s[:, d], m[:, d] + 2 * s[:, d], color=color, alpha=0.25, lw=0)
            ax.plot(z, m[:, d], color=color, lw=2.0, label=f"{label} mean ± 2 std")
        ax.plot([0.0], [start_s[d]], "x", color="red", ms=10, mew=2.5, label="conditioning point (z=0)")
        ax.plot([1.0], [goal[d]], "s", color="green", ms=8, label="goal (z=1)")
        ax.set_xlabel("phase z")
        ax.set_ylabel(f"{AXES[d] if d < 3 else f'dim {d}'} [{unit}]")
        ax.set_xlim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        if d == 0:
            ax.legend(fontsize=7, loc="best")
    if dim == 3:
        ax = fig.add_subplot(rows, cols, dim + 1, projection="3d")
        for demo in demos:
            ax.plot(demo[:, 0], demo[:, 1], demo[:, 2], color=GREY, lw=1.0)
        ax.plot(mean[:, 0], mean[:, 1], mean[:, 2], color=ORANGE, lw=2.0)
        ax.plot(cmean[:, 0], cmean[:, 1], cmean[:, 2], color=BLUE, lw=2.0)
        ax.scatter([start_s[0]], [start_s[1]], [start_s[2]], marker="x", color="red", s=80, linewidths=2.5)
        ax.scatter([goal[0]], [goal[1]], [goal[2]], marker="s", color="green", s=50)
        ax.set_xlabel(f"x [{unit}]")
        ax.set_ylabel(f"y [{unit}]")
        ax.set_zlabel(f"z [{unit}]")
        ax.set_title("3-D path in the target frame", fontsize=9)
    fig.suptitle("Interest-object position in the target frame: demonstrations and ProMPs", fontsize=10)
    if out is not None:
        out = Path(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out, dpi=120)
    return fig


def main(argv: Sequence[str] | None = None) -> dict:
    from torchrl_residual.demos import DEFAULT_DEMOS, load_demonstrations

    parser = argparse.ArgumentParser(description="Draw the paper's Fig. 3 for a demonstration file.")
    parser.add_argument(
        "demos",
        nargs="?",
        type=existing_file,
        default=str(DEFAULT_DEMOS),
        help="demonstrations (.npz or .csv)",
    )
    parser.add_argument("--out", default="promp.png", help="output image (PNG)")
    parser.add_argument("--num-basis", type=at_least(2), default=10, help="basis functions per dimension")
    parser.add_argument("--seed", type=at_least(0), default=0, help="seed of the new start drawn at z = 0")
    parser.add_argument(
        "--cond-std", type=positive_float, default=1e-3, help="std of the start observation [m]"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    try:
        demos = load_demonstrations(args.demos)
    except ValueError as err:
        parser.error(f"demos: {err}")
    trajectories = [d.position for d in demos]
    promp = ProMP.fit(trajectories, num_basis=args.num_basis)
    start = sample_start(promp, args.seed)
    cov_y = args.cond_std**2 * torch.eye(promp.dim, dtype=promp.dtype)
    conditioned = promp.condition(0.0, start, cov_y)
    fig = plot_promp(trajectories, promp, conditioned, start, out=args.out)
    plt.close(fig)
    summary = {
        "num_demos": len(trajectories),
        "num_basis": args.num_basis,
        "mean_final_std_mm": round(1e3 * promp.std(1.0).mean().item(), 4),
        "mean_start_std_mm": round(1e3 * promp.std(0.0).mean().item(), 4),
        "start_mm": [round(1e3 * v, 3) for v in start.tolist()],
        "seed": args.seed,
    }
    print(args.out)
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
