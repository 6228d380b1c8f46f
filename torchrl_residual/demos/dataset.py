"""Data sets of demonstrations on disk: the ``.npz`` format, motion-capture ``.csv`` files, and the loader.

A data set is one ``.npz`` file or a directory of motion-capture ``.csv`` exports, one per demonstration
(``docs/demonstrations.md``). Every reader validates (:class:`~torchrl_residual.demos.Demonstration`) and
raises ``ValueError`` naming the file, the demonstration and the problem.
"""

from __future__ import annotations

import csv
import io
import os
import re
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from torchrl_residual.demos.demonstration import Demonstration, build_demonstration

__all__ = [
    "CSV_COLUMNS",
    "FORMAT_VERSION",
    "MIN_DEMONSTRATIONS",
    "load_demonstrations",
    "read_csv_demonstration",
    "save_demonstrations",
    "write_csv_demonstration",
]

FORMAT_VERSION = 1
"""Version of the ``.npz`` layout written by :func:`save_demonstrations`."""
MIN_DEMONSTRATIONS = 2
"""Fewest demonstrations a data set may have (a ProMP needs a spread)."""
CSV_COLUMNS = ("t", "x", "y", "z", "qw", "qx", "qy", "qz")
"""Columns a motion-capture CSV must name in its header (any order, case-insensitive, extras ignored)."""

_FIELDS = ("t", "position", "quaternion")


# ---------------------------------------------------------------------------------------------- npz


def save_demonstrations(demos: Iterable[Demonstration], path: str | os.PathLike) -> Path:
    """Write demonstrations to one ``.npz`` data set (format in ``docs/demonstrations.md``).

    Keys: ``format_version`` (int scalar), ``names`` (unicode ``[N]``), and per demonstration ``i``
    ``demo_{i}/t [H_i]``, ``demo_{i}/position [H_i, 3]``, ``demo_{i}/quaternion [H_i, 4]`` (float64).
    The file is written to a temporary name and moved into place; parent directories are created.

    Returns:
        The path written.

    Raises:
        ValueError: ``demos`` holds something other than :class:`Demonstration`, fewer than
            ``MIN_DEMONSTRATIONS`` of them, or ``path`` does not end in ``.npz``.
    """
    demos = list(demos)
    for i, demo in enumerate(demos):
        if not isinstance(demo, Demonstration):
            raise ValueError(f"demos[{i}]: expected a Demonstration, got {type(demo).__name__}")
    if len(demos) < MIN_DEMONSTRATIONS:
        raise ValueError(f"demos: {len(demos)} demonstration(s), at least {MIN_DEMONSTRATIONS} are needed")
    path = Path(path)
    if path.suffix.lower() != ".npz":
        raise ValueError(f"path: {path} must end in .npz")
    arrays: dict[str, np.ndarray] = {
        "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
        "names": np.array([d.name for d in demos], dtype=np.str_),
    }
    for i, demo in enumerate(demos):
        arrays[f"demo_{i}/t"] = demo.t.numpy()
        arrays[f"demo_{i}/position"] = demo.position.numpy()
        arrays[f"demo_{i}/quaternion"] = demo.quaternion.numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _load_npz(path: Path) -> list[Demonstration]:
    try:
        archive = np.load(path, allow_pickle=False)
    except Exception as err:  # zip, pickle, EOF, OS errors alike: not a readable npz
        raise ValueError(f"{path}: cannot be read as an .npz archive ({type(err).__name__}: {err})") from None
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise ValueError(f"{path}: not an .npz archive (holds a single array)")
    with archive:
        keys = set(archive.files)

        def read(key: str, where: str) -> np.ndarray:
            if key not in keys:
                raise ValueError(f"{where}: missing array {key!r}")
            try:
                return archive[key]
            except Exception as err:
                raise ValueError(
                    f"{where}: array {key!r} cannot be read ({type(err).__name__}: {err})"
                ) from None

        version = read("format_version", str(path))
        if version.shape != () or version.dtype.kind not in "iu":
            raise ValueError(f"{path}: format_version must be an integer scalar, got {version!r}")
        if int(version) != FORMAT_VERSION:
            raise ValueError(
                f"{path}: format_version {int(version)} is not supported (expected {FORMAT_VERSION})"
            )
        names = read("names", str(path))
        if names.ndim != 1 or names.dtype.kind != "U":
            raise ValueError(
                f"{path}: names must be a 1-D array of strings, got shape {names.shape}, {names.dtype}"
            )
        if len(names) < MIN_DEMONSTRATIONS:
            raise ValueError(
                f"{path}: holds {len(names)} demonstration(s), at least {MIN_DEMONSTRATIONS} are needed"
            )
        demos = []
        for i, name in enumerate(names.tolist()):
            where = f"{path}, demonstration {i} ({name})"
            if not name:
                raise ValueError(f"{where}: empty name")
            t, position, quaternion = (read(f"demo_{i}/{field}", where) for field in _FIELDS)
            demos.append(build_demonstration(where, name, t, position, quaternion))
    return demos


# ---------------------------------------------------------------------------------------------- csv


def read_csv_demonstration(path: str | os.PathLike, name: str | None = None, *, index: int | None = None):
    """Read one demonstration from a motion-capture CSV export.

    The first non-blank line that is not a ``#`` comment is the header; it must name the columns
    ``t, x, y, z, qw, qx, qy, qz`` (any order, case-insensitive, surrounding blanks ignored; other
    columns are ignored). Every following non-blank line is one sample, comma separated. Time in
    seconds, position in metres, quaternion (w, x, y, z) of I in T.

    Args:
        path: the ``.csv`` file.
        name: the demonstration's name (default: the file's stem).
        index: position in a data set, used in error messages only.

    Raises:
        ValueError: the file is missing or unreadable, has no header, misses a column, has a row
            with too few fields or a non-number in a required column, or fails the checks of
            :class:`Demonstration`.
    """
    path = Path(path)
    name = path.stem if name is None else name
    where = (
        f"{path}, demonstration {index} ({name})" if index is not None else f"{path}, demonstration {name!r}"
    )
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"{where}: cannot be read ({type(err).__name__}: {err})") from None
    header: list[str] | None = None
    columns: list[int] = []  # where each of CSV_COLUMNS stands in a row
    rows: list[list[float]] = []
    reader = csv.reader(io.StringIO(text))
    try:
        for row in reader:
            line = reader.line_num
            if not any(cell.strip() for cell in row) or row[0].lstrip().startswith("#"):
                continue
            if header is None:
                header = [cell.strip().lower() for cell in row]
                columns = _header_columns(header, where, line)
            elif len(row) < len(header):
                raise ValueError(f"{where}: line {line} has {len(row)} fields, the header has {len(header)}")
            else:
                rows.append([_number(row[j], where, line, col) for col, j in zip(CSV_COLUMNS, columns)])
    except csv.Error as err:
        raise ValueError(f"{where}: not a readable CSV file ({err})") from None
    if header is None:
        raise ValueError(f"{where}: empty file (no header, no samples)")
    data = torch.tensor(rows, dtype=torch.float64).reshape(-1, len(CSV_COLUMNS))  # [H, 8]
    return build_demonstration(where, name, data[:, 0], data[:, 1:4], data[:, 4:8])


def write_csv_demonstration(demo: Demonstration, path: str | os.PathLike) -> Path:
    """Write one demonstration as a CSV with the header ``t,x,y,z,qw,qx,qy,qz`` (full float64 precision)."""
    if not isinstance(demo, Demonstration):
        raise ValueError(f"demo: expected a Demonstration, got {type(demo).__name__}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    data = torch.cat([demo.t[:, None], demo.pose], -1).numpy()  # [H, 8]
    np.savetxt(path, data, delimiter=",", header=",".join(CSV_COLUMNS), comments="", fmt="%.17g")
    return path


def _header_columns(header: list[str], where: str, line: int) -> list[int]:
    """Index of each of ``CSV_COLUMNS`` in a lower-cased header row, or ``ValueError`` naming the problem."""
    if all(_is_number(cell) for cell in header):
        raise ValueError(
            f"{where}: line {line} holds numbers, but a header naming the columns "
            f"{','.join(CSV_COLUMNS)} is required"
        )
    missing = [c for c in CSV_COLUMNS if c not in header]
    if missing:
        raise ValueError(f"{where}: missing column(s) {', '.join(missing)} (header: {','.join(header)})")
    dupes = sorted({c for c in CSV_COLUMNS if header.count(c) > 1})
    if dupes:
        raise ValueError(f"{where}: column(s) {', '.join(dupes)} appear more than once in the header")
    return [header.index(c) for c in CSV_COLUMNS]


def _number(cell: str, where: str, line: int, column: str) -> float:
    """``float(cell)``, or ``ValueError`` naming the line and the column."""
    try:
        return float(cell.strip())
    except ValueError:
        raise ValueError(
            f"{where}: line {line}, column {column!r}: {cell.strip()!r} is not a number"
        ) from None


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _natural_key(path: Path) -> list:
    return [int(s) if s.isdigit() else s.lower() for s in re.split(r"(\d+)", path.name)]


def _load_csv_dir(path: Path) -> list[Demonstration]:
    files = sorted(
        (p for p in path.iterdir() if p.suffix.lower() == ".csv" and p.is_file()), key=_natural_key
    )
    if len(files) < MIN_DEMONSTRATIONS:
        raise ValueError(
            f"{path}: directory holds {len(files)} .csv file(s), at least {MIN_DEMONSTRATIONS} "
            "demonstrations (one per file) are needed"
        )
    return [read_csv_demonstration(f, index=i) for i, f in enumerate(files)]


def load_demonstrations(path: str | os.PathLike) -> list[Demonstration]:
    """Load and validate a data set of demonstrations.

    Args:
        path: an ``.npz`` data set written by :func:`save_demonstrations`, or a directory of
            ``.csv`` files, one demonstration per file (read in natural order of the file names).

    Returns:
        ``N >= 2`` demonstrations, possibly of different lengths, quaternions renormalised and
        sign-consistent.

    Raises:
        ValueError: naming the file, the demonstration and the problem, for a missing or unreadable
            file, a file that is neither ``.npz`` nor ``.csv``, a single ``.csv`` (one demonstration),
            fewer than 2 demonstrations, and every check of :class:`Demonstration` and
            :func:`read_csv_demonstration`.

    Examples:
        >>> from torchrl_residual.demos import DEFAULT_DEMOS
        >>> demos = load_demonstrations(DEFAULT_DEMOS)
        >>> len(demos), demos[0].name, demos[0].position.shape[1], demos[0].quaternion.dtype
        (5, 'demo_0', 3, torch.float64)
        >>> load_demonstrations("missing.npz")
        Traceback (most recent call last):
            ...
        ValueError: missing.npz: no such file or directory
    """
    if not isinstance(path, (str, os.PathLike)):
        raise ValueError(f"path: expected a str or os.PathLike, got {type(path).__name__}")
    path = Path(path)
    if path.is_dir():
        return _load_csv_dir(path)
    if not path.exists():
        raise ValueError(f"{path}: no such file or directory")
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return _load_npz(path)
    if suffix == ".csv":
        raise ValueError(
            f"{path}: a single .csv file holds one demonstration, at least {MIN_DEMONSTRATIONS} are needed; "
            "pass the directory of .csv files (or use read_csv_demonstration for one file)"
        )
    raise ValueError(
        f"{path}: not a demonstration data set (expected an .npz file or a directory of .csv files)"
    )
