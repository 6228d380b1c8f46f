"""Fit the ProMP to your own motion-capture CSV files and draw it (the paper's Fig. 3).

Each demonstration is one CSV file with a header that names at least ``t, x, y, z, qw, qx, qy, qz``: the
pose of the interest object in the target object's frame (metres, seconds, unit quaternions w, x, y, z), as a
motion-capture system exports rigid bodies relative to another (``docs/demonstrations.md``). Run:

    python docs/examples/promp_from_csv.py --csv-dir my_takes/ --out promp.png

Without ``--csv-dir`` it first writes the shipped demonstrations as such CSV files into a temporary folder,
so it runs as it is. It prints the count and length of the demonstrations, the basis count chosen by held-out
log-likelihood, and the ProMP's standard deviation at the start and at the goal.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_residual.demos import DEFAULT_DEMOS, load_demonstrations, write_csv_demonstration  # noqa: E402
from torchrl_residual.promp import ProMP  # noqa: E402
from torchrl_residual.promp.plot import plot_promp  # noqa: E402


def export_shipped(folder: Path) -> Path:
    """The shipped set as one CSV file per demonstration, ``take_<i>.csv`` (a stand-in for your takes)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i, demo in enumerate(load_demonstrations(DEFAULT_DEMOS)):
        write_csv_demonstration(demo, folder / f"take_{i}.csv")
    return folder


def fit(csv_dir: Path, out: Path, candidates=(4, 6, 8, 10, 12, 15, 20)) -> dict:
    demos = load_demonstrations(csv_dir)  # ValueError naming the file, the demonstration and the problem
    positions = [d.position for d in demos]  # each [H_i, 3], metres, I in T
    num_basis, _ = ProMP.select_num_basis(
        positions, [n for n in candidates if n < min(len(p) for p in positions)]
    )
    promp = ProMP.fit(positions, num_basis=num_basis)
    start = positions[0][0]  # [3]: condition on the first take's start
    conditioned = promp.condition(0.0, start, cov_y=1e-6)  # 1 mm std on the observed start
    figure = plot_promp(positions, promp, conditioned, start, out=out)
    plt.close(figure)
    phases = torch.tensor([0.0, 1.0], dtype=positions[0].dtype)
    std = promp.std(phases)  # [2, 3]
    return {
        "demonstrations": len(demos),
        "samples": [len(p) for p in positions],
        "num_basis": int(num_basis),
        "std_start_mm": (std[0] * 1e3).tolist(),
        "std_goal_mm": (std[1] * 1e3).tolist(),
        "figure": str(out),
    }


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--csv-dir", type=Path, default=None, help="a folder of .csv takes (default: the shipped set)"
    )
    parser.add_argument("--out", type=Path, default=Path("promp.png"))
    args = parser.parse_args(argv)
    if args.csv_dir is not None and not args.csv_dir.is_dir():
        parser.error(f"--csv-dir: {args.csv_dir} is not a folder")
    with tempfile.TemporaryDirectory() as tmp:
        csv_dir = args.csv_dir or export_shipped(Path(tmp) / "takes")
        result = fit(csv_dir, args.out)
    print(f"{result['demonstrations']} demonstrations of {result['samples']} samples; "
          f"{result['num_basis']} basis functions by held-out log-likelihood")  # fmt: skip
    print("std at the start (mm):", [round(v, 2) for v in result["std_start_mm"]])
    print("std at the goal (mm): ", [round(v, 2) for v in result["std_goal_mm"]])
    print("figure:", result["figure"])
    return result


if __name__ == "__main__":
    main()
