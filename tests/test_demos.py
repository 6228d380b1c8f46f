"""Tests of the demonstration data type, its files and their validation, and the start region."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest
import torch

from torchrl_residual.demos import (
    DEFAULT_DEMOS,
    GOAL_POSE,
    Demonstration,
    StartRegion,
    load_demonstrations,
    read_csv_demonstration,
    save_demonstrations,
    write_csv_demonstration,
)
from torchrl_residual.geometry import axis_angle_to_quat, quat_angle

H = 40


def _arrays(h: int = H, seed: int = 0) -> dict[str, np.ndarray]:
    """A valid demonstration: smooth position, small rotations, 100 Hz."""
    rng = np.random.default_rng(seed)
    t = 0.5 + np.arange(h) / 100.0
    s = np.linspace(0.0, 1.0, h)[:, None]
    position = (1 - s) * (rng.uniform(-0.03, 0.03, 3) + [0, 0, 0.15])  # [H, 3] ends at the goal
    rotvec = torch.from_numpy((1 - s) * rng.uniform(-0.05, 0.05, 3))
    quaternion = axis_angle_to_quat(rotvec).numpy()  # [H, 4]
    return {"t": t, "position": position, "quaternion": quaternion}


def _write_npz(path, demos: list[dict], names=None, version=1, drop=()) -> None:
    arrays = {
        "format_version": np.array(version),
        "names": np.array(names or [f"demo_{i}" for i in range(len(demos))]),
    }
    for i, d in enumerate(demos):
        for field, value in d.items():
            arrays[f"demo_{i}/{field}"] = value
    for key in drop:
        arrays.pop(key)
    np.savez(path, **arrays)


def _csv_text(d: dict, columns=("t", "x", "y", "z", "qw", "qx", "qy", "qz")) -> str:
    table = {
        "t": d["t"],
        **dict(zip("xyz", d["position"].T)),
        **dict(zip(("qw", "qx", "qy", "qz"), d["quaternion"].T)),
    }
    lines = [",".join(columns)] + [
        ",".join(repr(float(table[c][k])) for c in columns) for k in range(len(d["t"]))
    ]
    return "\n".join(lines) + "\n"


def _good(n: int = 3) -> list[dict]:
    return [_arrays(H + 7 * i, seed=i) for i in range(n)]


def _bad_npz(**change):
    """An npz of 3 demonstrations whose demonstration 1 gets ``change`` applied to its arrays."""

    def build(tmp_path):
        demos = _good()
        for field, fn in change.items():
            demos[1][field] = fn(demos[1][field])
        path = tmp_path / "demos.npz"
        _write_npz(path, demos)
        return path

    return build


def _bad_csv_dir(edit):
    """A directory of 3 CSV files whose second file's text is ``edit(text)``."""

    def build(tmp_path):
        for i, d in enumerate(_good()):
            text = _csv_text(d)
            path = tmp_path / f"demo_{i}.csv"
            if i == 1 and edit is None:  # bytes that are not UTF-8
                path.write_bytes(b"t,x\n\xff\xfe\x00\x81garbage")
            else:
                path.write_text(edit(text) if i == 1 else text)
        return tmp_path

    return build


def _set(a, index, value):
    a = a.copy()
    a[index] = value
    return a


def _file(name: str, content: bytes | str):
    def build(tmp_path):
        path = tmp_path / name
        path.write_bytes(content if isinstance(content, bytes) else content.encode())
        return path

    return build


def _corrupt_zip(tmp_path):
    path = tmp_path / "demos.npz"
    _write_npz(path, _good())
    data = bytearray(path.read_bytes())
    data[len(data) // 3 : len(data) // 3 + 64] = bytes(64)  # zero a block inside a member
    path.write_bytes(bytes(data))
    return path


def _truncated_zip(tmp_path):
    path = tmp_path / "demos.npz"
    _write_npz(path, _good())
    path.write_bytes(path.read_bytes()[:500])
    return path


def _npy_as_npz(tmp_path):
    path = tmp_path / "demos.npz"
    with open(path, "wb") as f:
        np.save(f, np.zeros(3))
    return path


def _one_demo_npz(tmp_path):
    path = tmp_path / "demos.npz"
    _write_npz(path, _good(1))
    return path


def _single_csv(tmp_path):
    path = tmp_path / "demo_0.csv"
    path.write_text(_csv_text(_arrays()))
    return path


def _one_csv_dir(tmp_path):
    (tmp_path / "demo_0.csv").write_text(_csv_text(_arrays()))
    return tmp_path


def _npz_variant(**kwargs):
    def build(tmp_path):
        path = tmp_path / "demos.npz"
        _write_npz(path, _good(), **kwargs)
        return path

    return build


DEMO_1 = r"demos\.npz, demonstration 1 \(demo_1\): "
CSV_1 = r"demo_1\.csv, demonstration 1 \(demo_1\): "

MALFORMED = {
    "missing file": (lambda p: p / "nothing.npz", r"nothing\.npz: no such file"),
    "missing directory": (lambda p: p / "no_dir" / "x.npz", r"x\.npz: no such file"),
    "not npz or csv": (_file("demos.txt", "t,x\n1,2\n"), r"demos\.txt: not a demonstration data set"),
    "empty npz file": (_file("demos.npz", b""), r"demos\.npz: cannot be read as an \.npz archive"),
    "text file named npz": (_file("demos.npz", "hello"), r"demos\.npz: cannot be read as an \.npz archive"),
    "npy file named npz": (_npy_as_npz, r"demos\.npz: not an \.npz archive"),
    "corrupted zip": (_corrupt_zip, r"demos\.npz(, demonstration \d \(demo_\d\))?: .*cannot be read"),
    "truncated zip": (_truncated_zip, r"demos\.npz: cannot be read as an \.npz archive"),
    "no format_version": (
        _npz_variant(drop=("format_version",)),
        r"demos\.npz: missing array 'format_version'",
    ),
    "unknown format_version": (_npz_variant(version=7), r"format_version 7 is not supported"),
    "names not strings": (_npz_variant(names=[1, 2, 3]), r"names must be a 1-D array of strings"),
    "missing array": (
        _npz_variant(drop=("demo_2/quaternion",)),
        r"demonstration 2 \(demo_2\): missing array",
    ),
    "fewer than 2 demos (npz)": (_one_demo_npz, r"holds 1 demonstration\(s\), at least 2"),
    "fewer than 2 demos (single csv)": (
        _single_csv,
        r"demo_0\.csv: a single \.csv file holds one demonstration",
    ),
    "fewer than 2 demos (csv dir)": (_one_csv_dir, r"directory holds 1 \.csv file\(s\), at least 2"),
    "nan position": (
        _bad_npz(position=lambda a: _set(a, (17, 1), np.nan)),
        DEMO_1 + "position .*NaN.* sample 17",
    ),
    "inf time": (_bad_npz(t=lambda a: _set(a, 5, np.inf)), DEMO_1 + "time .*Inf.* sample 5"),
    "nan quaternion": (
        _bad_npz(quaternion=lambda a: _set(a, (3, 0), np.nan)),
        DEMO_1 + "quaternion .*sample 3",
    ),
    "position [H, 2]": (_bad_npz(position=lambda a: a[:, :2]), DEMO_1 + r"position has shape \(47, 2\)"),
    "quaternion [H, 3]": (
        _bad_npz(quaternion=lambda a: a[:, :3]),
        DEMO_1 + r"quaternion has shape \(47, 3\)",
    ),
    "time [H, 1]": (_bad_npz(t=lambda a: a[:, None]), DEMO_1 + r"time has shape \(47, 1\)"),
    "text in numeric npz": (_bad_npz(t=lambda a: a.astype(str)), DEMO_1 + "time is not real-valued"),
    "fewer than 10 samples": (
        _bad_npz(**{k: (lambda a: a[:9]) for k in ("t", "position", "quaternion")}),
        DEMO_1 + "has 9 samples, at least 10",
    ),
    "time not increasing": (
        _bad_npz(t=lambda a: _set(a, 17, a[16])),
        DEMO_1 + "time is not increasing at sample 17",
    ),
    "time going back": (
        _bad_npz(t=lambda a: _set(a, 30, 0.0)),
        DEMO_1 + "time is not increasing at sample 30",
    ),
    "non-unit quaternion": (
        _bad_npz(quaternion=lambda a: _set(a, 12, a[12] * 1.02)),
        DEMO_1 + r"quaternion is not unit at sample 12 \(norm 1\.02",
    ),
    "zero quaternion": (
        _bad_npz(quaternion=lambda a: _set(a, 4, 0.0)),
        DEMO_1 + "quaternion is not unit at sample 4",
    ),
    "mismatched lengths": (
        _bad_npz(position=lambda a: a[:-1]),
        DEMO_1 + "lengths differ: time has 47 samples, position 46, quaternion 47",
    ),
    "csv missing column": (
        _bad_csv_dir(lambda s: s.replace("qz", "q_z", 1)),
        CSV_1 + "missing column\\(s\\) qz",
    ),
    "csv no header": (
        _bad_csv_dir(lambda s: s.split("\n", 1)[1]),
        CSV_1 + "line 1 holds numbers, but a header",
    ),
    "csv text in numeric column": (
        _bad_csv_dir(lambda s: s.replace("\n", "\n0.1,abc,0,0,1,0,0,0\n", 1)),
        CSV_1 + "line 2, column 'x': 'abc' is not a number",
    ),
    "csv empty cell": (
        _bad_csv_dir(lambda s: s.replace("\n", "\n0.1,,0,0,1,0,0,0\n", 1)),
        CSV_1 + "line 2, column 'x': '' is not a number",
    ),
    "csv short row": (
        _bad_csv_dir(lambda s: s + "9.0,1,2\n"),
        CSV_1 + "line 49 has 3 fields, the header has 8",
    ),
    "csv empty file": (_bad_csv_dir(lambda s: ""), CSV_1 + "empty file"),
    "csv header only": (_bad_csv_dir(lambda s: s.split("\n", 1)[0]), CSV_1 + "has 0 samples, at least 10"),
    "csv binary garbage": (_bad_csv_dir(None), CSV_1 + "cannot be read"),
    "csv nan": (
        _bad_csv_dir(lambda s: s.replace("\n", "\n0.001,nan,0,0,1,0,0,0\n", 1)),
        CSV_1 + "position contains NaN or Inf at sample 0",
    ),
    "csv time not increasing": (
        _bad_csv_dir(lambda s: s + "0.0,0,0,0,1,0,0,0\n"),
        CSV_1 + "time is not increasing at sample 47",
    ),
    "csv duplicate column": (
        _bad_csv_dir(lambda s: s.replace("\n", ",0\n").replace("qz,0", "qz,x", 1)),
        CSV_1 + "column\\(s\\) x appear more than once",
    ),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_input_raises_value_error_naming_file_demo_and_problem(case, tmp_path):
    build, pattern = MALFORMED[case]
    path = build(tmp_path)
    with pytest.raises(ValueError, match=re.compile(pattern, re.IGNORECASE)):
        load_demonstrations(path)


def test_save_load_round_trip_keeps_names_lengths_and_values_exactly(tmp_path):
    demos = [
        Demonstration(f"run {i}", **{k: torch.from_numpy(v) for k, v in d.items()})
        for i, d in enumerate(_good())
    ]
    path = save_demonstrations(demos, tmp_path / "sub" / "set.npz")
    assert path == tmp_path / "sub" / "set.npz" and not list(path.parent.glob("*.tmp"))
    loaded = load_demonstrations(path)
    assert [d.name for d in loaded] == ["run 0", "run 1", "run 2"]
    assert [d.num_samples for d in loaded] == [40, 47, 54]
    for a, b in zip(demos, loaded):
        for field in ("t", "position", "quaternion"):
            x, y = getattr(a, field), getattr(b, field)
            assert y.dtype == torch.float64 and torch.equal(x, y)
    with np.load(path) as raw:  # the documented layout
        assert int(raw["format_version"]) == 1 and raw["demo_2/position"].shape == (54, 3)


def test_save_rejects_bad_inputs(tmp_path):
    demo = Demonstration("a", **{k: torch.from_numpy(v) for k, v in _arrays().items()})
    with pytest.raises(ValueError, match="at least 2"):
        save_demonstrations([demo], tmp_path / "x.npz")
    with pytest.raises(ValueError, match=r"demos\[1\]: expected a Demonstration"):
        save_demonstrations([demo, "b"], tmp_path / "x.npz")
    with pytest.raises(ValueError, match=r"must end in \.npz"):
        save_demonstrations([demo, demo], tmp_path / "x.npy")


def test_csv_directory_loads_in_natural_order_with_free_column_order_and_extra_columns(tmp_path):
    good = _good(3)
    columns = ("qz", "frame", "X", "t", " y ", "z", "qw", "qx", "qy", "marker_err")
    for i, d in enumerate(good):
        table = _csv_text(d).splitlines()
        text = "# exported by mocap\n\n" + _reorder(table, columns) + "\n"
        (tmp_path / f"take_{[2, 10, 1][i]}.csv").write_text(text)
    (tmp_path / "notes.txt").write_text("ignored")
    loaded = load_demonstrations(tmp_path)
    assert [d.name for d in loaded] == ["take_1", "take_2", "take_10"]
    by_name = {"take_2": good[0], "take_10": good[1], "take_1": good[2]}
    for demo in loaded:
        ref = by_name[demo.name]
        np.testing.assert_array_equal(demo.t.numpy(), ref["t"])
        np.testing.assert_array_equal(demo.position.numpy(), ref["position"])
        np.testing.assert_allclose(demo.quaternion.numpy(), ref["quaternion"], rtol=0, atol=1e-15)


def _reorder(lines: list[str], columns) -> str:
    header = lines[0].split(",")
    out = [",".join(columns)]
    for k, line in enumerate(lines[1:]):
        cells = dict(zip(header, line.split(",")))
        cells.update({"frame": str(k), "marker_err": "0.1"})
        out.append(",".join(cells[c.strip().lower()] for c in columns))
    return "\n".join(out)


def test_csv_write_read_round_trip(tmp_path):
    demo = Demonstration("d", **{k: torch.from_numpy(v) for k, v in _arrays().items()})
    path = write_csv_demonstration(demo, tmp_path / "d.csv")
    assert path.read_text().splitlines()[0] == "t,x,y,z,qw,qx,qy,qz"
    back = read_csv_demonstration(path)
    assert back.name == "d"
    assert torch.equal(back.t, demo.t) and torch.equal(back.position, demo.position)
    assert torch.allclose(back.quaternion, demo.quaternion, rtol=0, atol=1e-15)


def test_sign_flips_between_samples_are_fixed_silently():
    d = _arrays(60)
    q = d["quaternion"].copy()
    flips = np.zeros(60, dtype=bool)
    flips[[0, 7, 8, 9, 30, 59]] = True
    d["quaternion"] = np.where(flips[:, None], -q, q)
    demo = Demonstration("flipped", **{k: torch.from_numpy(v) for k, v in d.items()})
    assert demo.quaternion[0, 0] >= 0
    np.testing.assert_allclose(demo.quaternion.numpy(), q, rtol=0, atol=1e-15)  # all back on one hemisphere
    assert ((demo.quaternion[1:] * demo.quaternion[:-1]).sum(-1) > 0).all()


def test_sign_consistency_follows_a_rotation_past_180_degrees():
    # A rotation about z from 0 to 270 degrees: the sign-consistent path passes w < 0 without jumps.
    angle = torch.linspace(0, 1.5 * math.pi, 50, dtype=torch.float64)
    q = axis_angle_to_quat(torch.stack([0 * angle, 0 * angle, angle], -1))
    q = torch.where(q[:, :1] < 0, -q, q)  # canonical w >= 0: a jump at 180 degrees
    demo = Demonstration("spin", torch.arange(50.0), torch.zeros(50, 3), q)
    assert ((demo.quaternion[1:] * demo.quaternion[:-1]).sum(-1) > 0.99).all()
    assert demo.quaternion[-1, 0] < 0
    assert quat_angle(demo.quaternion, q).max() < 1e-12  # the same rotations


def test_small_norm_deviations_are_renormalised():
    d = _arrays()
    scale = 1.0 + np.linspace(-0.009, 0.009, H)[:, None]
    raw = d["quaternion"] * scale
    demo = Demonstration("noisy", d["t"], d["position"], raw)
    np.testing.assert_allclose(demo.quaternion.norm(dim=-1).numpy(), 1.0, rtol=0, atol=1e-15)
    np.testing.assert_allclose(demo.quaternion.numpy(), d["quaternion"], rtol=0, atol=1e-15)
    assert demo.t.dtype == demo.position.dtype == demo.quaternion.dtype == torch.float64


def test_demonstration_constructor_validates_and_has_properties():
    d = _arrays()
    demo = Demonstration("a", d["t"].tolist(), d["position"], torch.from_numpy(d["quaternion"]).float())
    assert len(demo) == H and demo.num_samples == H and demo.pose.shape == (H, 7)
    assert demo.duration == pytest.approx(0.39) and "H=40" in repr(demo)
    with pytest.raises(ValueError, match="Demonstration.name"):
        Demonstration("", d["t"], d["position"], d["quaternion"])
    with pytest.raises(ValueError, match=r"demonstration 'b': time is not increasing at sample 1"):
        Demonstration("b", d["t"][::-1].copy(), d["position"], d["quaternion"])
    with pytest.raises(ValueError, match=r"demonstration 'c': position is not real-valued"):
        Demonstration("c", d["t"], d["position"] > 0, d["quaternion"])


def test_load_rejects_non_path():
    with pytest.raises(ValueError, match="path: expected a str or os.PathLike"):
        load_demonstrations(3)


# ------------------------------------------------------------------------------------------ region


def test_goal_pose_is_identity():
    assert GOAL_POSE.dtype == torch.float64
    assert torch.equal(GOAL_POSE, torch.tensor([0, 0, 0, 1, 0, 0, 0], dtype=torch.float64))


def test_start_region_defaults():
    r = StartRegion()
    assert r.center == (0.0, 0.0, 0.15) and r.half_extent == (0.03, 0.03, 0.02)
    assert r.max_angle_deg == (3.0, 3.0, 3.0)
    assert torch.allclose(r.low, torch.tensor([-0.03, -0.03, 0.13], dtype=torch.float64))
    assert torch.allclose(r.high, torch.tensor([0.03, 0.03, 0.17], dtype=torch.float64))


def test_start_region_sample_is_deterministic_uniform_and_inside():
    r = StartRegion()
    a = r.sample(4000, torch.Generator().manual_seed(3))
    b = r.sample(4000, torch.Generator().manual_seed(3))
    assert a.shape == (4000, 7) and a.dtype == torch.float64 and torch.equal(a, b)
    assert torch.equal(r.sample(10, torch.Generator().manual_seed(3)), a[:10])  # prefix-stable
    assert not torch.equal(a, r.sample(4000, torch.Generator().manual_seed(4)))
    assert r.contains(a).all()
    # Uniform in the box: mean at the centre, std = half_extent / sqrt(3) (within 5 %).
    pos = a[:, :3]
    assert torch.allclose(pos.mean(0), torch.tensor(r.center, dtype=torch.float64), atol=1.5e-3)
    assert torch.allclose(
        pos.std(0), torch.tensor(r.half_extent, dtype=torch.float64) / math.sqrt(3), rtol=0.05
    )
    # Rotation-vector components uniform in +-3 degrees; the extremes come close to the bounds.
    from torchrl_residual.geometry import quat_to_axis_angle

    rv = torch.rad2deg(quat_to_axis_angle(a[:, 3:]))
    assert rv.abs().max() <= 3.0 + 1e-9 and rv.abs().max() > 2.95
    assert torch.allclose(rv.std(0), torch.full((3,), 3.0 / math.sqrt(3), dtype=torch.float64), rtol=0.05)
    assert torch.allclose(a[:, 3:].norm(dim=-1), torch.ones(4000, dtype=torch.float64))


def test_start_region_sample_dtype_and_float32_contains():
    r = StartRegion()
    a = r.sample(500, torch.Generator().manual_seed(0), dtype=torch.float32)
    assert a.dtype == torch.float32 and r.contains(a).all()
    assert r.sample(0, torch.Generator()).shape == (0, 7)


def test_start_region_contains_rejects_outside_and_batches():
    r = StartRegion()
    inside = torch.tensor([0.0, 0.0, 0.15, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    cases = inside.repeat(2, 3, 1)  # [2, 3, 7]
    cases[0, 1, 0] = 0.031  # x out of the box
    cases[0, 2, 2] = 0.125  # z below
    q_tilt = axis_angle_to_quat(torch.tensor([0.0, math.radians(3.2), 0.0], dtype=torch.float64))
    cases[1, 0, 3:] = q_tilt  # 3.2 degrees about y
    cases[1, 1, 3:] = -axis_angle_to_quat(torch.tensor([0.0, 0.0, math.radians(2.9)], dtype=torch.float64))
    cases[1, 2, :3] = torch.tensor([0.03, -0.03, 0.17], dtype=torch.float64)  # on the corner
    expected = torch.tensor([[True, False, False], [False, True, True]])
    assert torch.equal(r.contains(cases), expected)


@pytest.mark.parametrize(
    "kwargs, pattern",
    [
        ({"half_extent": (0.01, -0.01, 0.0)}, "half_extent: must be non-negative"),
        ({"max_angle_deg": (3.0, 3.0, 120.0)}, r"max_angle_deg: must lie in \[0, 90\]"),
        ({"center": (0.0, 0.1)}, "center: expected 3 numbers"),
        ({"center": (0.0, float("nan"), 0.1)}, "center: values must be finite"),
        ({"center": "abc"}, "center: expected 3 numbers"),
    ],
)
def test_start_region_validates_fields(kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        StartRegion(**kwargs)


def test_start_region_validates_inputs():
    r = StartRegion()
    for n in (-1, 2.0, True):
        with pytest.raises(ValueError, match="n must be a non-negative int"):
            r.sample(n, torch.Generator())
    with pytest.raises(ValueError, match=r"shape \[\*B, 7\]"):
        r.contains(torch.zeros(3, 6))
    with pytest.raises(ValueError, match="NaN or Inf"):
        r.contains(torch.full((7,), float("nan")))
    with pytest.raises(ValueError, match="norm deviates"):
        r.contains(torch.tensor([0, 0, 0.15, 2.0, 0, 0, 0]))


def test_region_is_hashable_frozen_and_lists_become_tuples():
    r = StartRegion(center=[0.0, 0.0, 0.1])
    assert r.center == (0.0, 0.0, 0.1) and hash(r) == hash(StartRegion(center=(0.0, 0.0, 0.1)))
    with pytest.raises(AttributeError):
        r.center = (0.0, 0.0, 0.0)


def test_default_demos_file_is_shipped_and_small():
    assert DEFAULT_DEMOS.is_file() and DEFAULT_DEMOS.stat().st_size < 1_000_000
