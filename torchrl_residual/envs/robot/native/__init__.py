"""Native (C) 1 kHz loop of the Cartesian impedance controller (paper Sec. III-A), built at first use.

``impedance.c`` runs the per-tick law of
:class:`~torchrl_residual.envs.robot.controller.CartesianImpedanceController` and the whole control step
(set-point filter, law, ``ctrl``, ``mj_step2`` + ``mj_step1``, warning check) in one call per policy step,
where the Python loop makes about 30 NumPy/MuJoCo calls per tick (``benchmarks/env_step.py`` times both;
``tests/test_native_loop.py`` checks them against each other).

Build: the first :func:`load_library` compiles ``impedance.c`` with the system C compiler (``$CC``, else
``cc``/``gcc``) against the mujoco wheel's headers and ``libmujoco``, into a cache directory
(``$TORCHRL_RESIDUAL_CACHE``, else ``$XDG_CACHE_HOME/torchrl_residual`` or ``~/.cache/torchrl_residual``)
under a name keyed by the source, the mujoco version and the flags, with an atomic rename; later processes
load the cached library. Without a compiler, or if the build fails, it warns once and returns ``None`` (the
controller then runs its Python loop). ``TORCHRL_RESIDUAL_NATIVE=0`` disables the native loop.
"""

from __future__ import annotations

import ctypes
import glob
import hashlib
import os
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import mujoco
import numpy as np

__all__ = ["load_library", "native_available", "NativeLoop", "DISABLE_ENV", "CACHE_ENV", "build_error"]

DISABLE_ENV = "TORCHRL_RESIDUAL_NATIVE"
CACHE_ENV = "TORCHRL_RESIDUAL_CACHE"
_SOURCE = Path(__file__).with_name("impedance.c")
# No FMA contraction: the loop then rounds like the NumPy path (differences stay at the 1e-15 level).
_CFLAGS = ["-O2", "-fPIC", "-shared", "-std=c99", "-ffp-contract=off", "-fno-fast-math"]

_lock = threading.Lock()
_lib: ctypes.CDLL | None = None
_tried = False
_error: str | None = None


def _disabled() -> bool:
    return os.environ.get(DISABLE_ENV, "1").strip().lower() in ("0", "false", "no", "off")


def _cache_dir() -> Path:
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "torchrl_residual"


def _mujoco_paths() -> tuple[Path, Path]:
    """The wheel's include directory and its ``libmujoco.so.X`` (the one the Python bindings load)."""
    root = Path(mujoco.__file__).parent
    include = root / "include"
    libs = sorted(glob.glob(str(root / "libmujoco.so*"))) or sorted(glob.glob(str(root / "libmujoco*.dylib")))
    if not (include / "mujoco" / "mujoco.h").is_file() or not libs:
        raise RuntimeError(f"mujoco headers or library not found under {root}")
    return include, Path(libs[-1])


def _compiler() -> str | None:
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _build() -> Path:
    """Compile (or find in the cache) the shared library; raises ``RuntimeError`` with the reason."""
    include, lib = _mujoco_paths()
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found ($CC, cc, gcc, clang)")
    source = _SOURCE.read_bytes()
    key = hashlib.sha256(
        b"\0".join([source, mujoco.__version__.encode(), " ".join(_CFLAGS).encode(), str(lib).encode()])
    ).hexdigest()[:16]
    cache = _cache_dir()
    target = cache / f"impedance-{key}.so"
    if target.is_file():
        return target
    cache.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".impedance-", suffix=".so", dir=cache)
    os.close(fd)
    cmd = [
        cc, *_CFLAGS, f"-I{include}", str(_SOURCE), "-o", tmp,
        f"-L{lib.parent}", f"-l:{lib.name}", f"-Wl,-rpath,{lib.parent}", "-lm",
    ]  # fmt: skip
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if proc.returncode != 0:
            raise RuntimeError(f"compilation failed ({' '.join(cmd)}):\n{proc.stderr.strip()}")
        os.replace(tmp, target)  # atomic: concurrent builders each write their own temporary file
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return target


def _bind(path: Path) -> ctypes.CDLL:
    lib = ctypes.CDLL(str(path))
    vp, ip = ctypes.c_void_p, ctypes.c_int
    lib.tr_header_version.restype = ip
    lib.tr_max_joints.restype = ip
    for name in ("tr_law", "tr_compute", "tr_control_loop", "tr_chain_kinematics"):
        getattr(lib, name).restype = ip
    lib.tr_chain_kinematics.argtypes = [vp, vp, vp, vp, vp]
    lib.tr_law.argtypes = [vp, vp, vp, ip]
    lib.tr_compute.argtypes = [vp, vp, vp]
    lib.tr_control_loop.argtypes = [vp, vp, vp, ip, ip, vp]
    if lib.tr_header_version() != mujoco.mj_version():
        raise RuntimeError(
            f"built against mujoco headers {lib.tr_header_version()}, running {mujoco.mj_version()}"
        )
    return lib


def load_library() -> ctypes.CDLL | None:
    """The compiled loop (building it at the first call), or ``None`` with a single warning if it cannot be
    built or loaded, or ``None`` silently when ``TORCHRL_RESIDUAL_NATIVE=0``."""
    global _lib, _tried, _error
    if _disabled():
        return None
    with _lock:
        if not _tried:
            _tried = True
            try:
                _lib = _bind(_build())
            except Exception as err:  # never crash: the Python loop is always there
                _error = f"{type(err).__name__}: {err}"
                warnings.warn(
                    f"torchrl_residual: native impedance loop unavailable, using the Python loop ({_error})",
                    RuntimeWarning,
                    stacklevel=2,
                )
        return _lib


def native_available() -> bool:
    """Whether the native loop can be used in this process (builds it if needed)."""
    return load_library() is not None


def build_error() -> str | None:
    """Why the last build failed (``None`` if it did not, or was not tried)."""
    return _error


def _ptr(a: np.ndarray) -> int:
    return a.ctypes.data


_POINTERS = "G1 G2 limits block_B block_c p_des q_des a_p_tgt q_tgt q_ns tau_prev jac".split()


class _Controller(ctypes.Structure):
    """Mirror of ``tr_controller`` in ``impedance.c`` (same field order)."""

    _fields_ = [
        ("n", ctypes.c_int),
        ("site", ctypes.c_int),
        ("qadr", ctypes.c_int),
        ("dadr", ctypes.c_int),
        ("has_block", ctypes.c_int),
        ("rk4", ctypes.c_int),
        ("actuators", ctypes.c_void_p),
        ("alpha", ctypes.c_double),
        ("reg", ctypes.c_double),
        ("rate_step", ctypes.c_double),
        *[(name, ctypes.c_void_p) for name in _POINTERS],
        ("chain", ctypes.c_int),
        ("n_frames", ctypes.c_int),
        ("chain_static", ctypes.c_void_p),
        ("chain_axis", ctypes.c_void_p),
        ("chain_revolute", ctypes.c_void_p),
        ("chain_base", ctypes.c_void_p),
    ]


class NativeLoop:
    """The native law and control step bound to one controller's state buffers (shared, not copied).

    Built by :class:`~torchrl_residual.envs.robot.controller.CartesianImpedanceController`
    (``loop="native"``); the controller's set-point, filter state, null-space posture and torque-rate state
    are the very arrays the C code reads and writes, so the Python and native ticks can be mixed freely. With
    the pytorch-kinematics backend the controller's exported chain (``controller.chain_arrays``,
    :func:`~torchrl_residual.envs.robot.kinematics.export_chain`) and its root pose in the world (set at each
    ``reset``) give the C code the TCP pose and Jacobian instead of MuJoCo.
    """

    def __init__(self, lib: ctypes.CDLL, controller):
        c = controller
        if c.n > lib.tr_max_joints():
            raise ValueError(f"joints: the native loop supports up to {lib.tr_max_joints()}, got {c.n}")
        self._lib = lib
        self._controller = c
        self._m = c.model._address
        self._d = c.data._address
        keep = {
            "actuators": np.ascontiguousarray(c.actuator_ids, dtype=np.int32),
            "G1": np.ascontiguousarray(c._G1, dtype=np.float64),
            "G2": np.ascontiguousarray(c._G2, dtype=np.float64),
            "limits": np.ascontiguousarray(c.torque_limits, dtype=np.float64),
            "block_B": np.ascontiguousarray(c._block_B, dtype=np.float64),
            "block_c": np.ascontiguousarray(c._block_c, dtype=np.float64),
            "jac": np.zeros(6 * c.model.nv),
        }
        shared = {
            "p_des": c._p_des, "q_des": c._q_des, "a_p_tgt": c._a_p_tgt, "q_tgt": c._q_tgt,
            "q_ns": c._q_ns, "tau_prev": c._tau_prev,
        }  # fmt: skip
        for name, a in shared.items():  # the C code must see the controller's own memory
            if a.dtype != np.float64 or not a.flags.c_contiguous:
                raise RuntimeError(f"controller buffer {name} is not a contiguous float64 array")
        chain = getattr(c, "chain_arrays", None)
        if chain is not None:
            keep["chain_static"] = np.ascontiguousarray(chain.static.reshape(-1), dtype=np.float64)
            keep["chain_axis"] = np.ascontiguousarray(chain.axis.reshape(-1), dtype=np.float64)
            keep["chain_revolute"] = np.ascontiguousarray(chain.revolute, dtype=np.int32)
            base = c._T_wb  # [4, 4], the controller's own buffer (reset writes it)
            if base.dtype != np.float64 or not base.flags.c_contiguous:
                raise RuntimeError("controller buffer T_wb is not a contiguous float64 array")
            shared_chain = {"chain_base": base}
        else:
            shared_chain = {}
        self._keep = keep  # alive as long as the struct points at them
        self._struct = _Controller(
            n=c.n,
            site=c.site_id,
            qadr=c._qslice.start,
            dadr=c._dslice.start,
            has_block=1 if c.block_ids else 0,
            rk4=1 if c.model.opt.integrator == mujoco.mjtIntegrator.mjINT_RK4 else 0,
            alpha=c._alpha,
            reg=c._reg,
            rate_step=c._rate_step,
            chain=1 if chain is not None else 0,
            n_frames=0 if chain is None else len(chain.revolute),
            **{k: _ptr(v) for k, v in {**keep, **shared, **shared_chain}.items()},
        )
        self._sp = ctypes.addressof(self._struct)
        self._out = np.zeros(3, dtype=np.int32)
        self._outp = _ptr(self._out)

    def chain_kinematics(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The exported chain's TCP position ``[3]``, orientation matrix ``[3, 3]`` and Jacobian ``[6, n]`` in
        the world at joint positions ``q [n]``, as the C loop computes them (for tests and tools)."""
        if getattr(self._controller, "chain_arrays", None) is None:
            raise RuntimeError("chain_kinematics: the controller has no exported chain (backend 'mujoco')")
        q = np.ascontiguousarray(q, dtype=np.float64)
        if q.shape != (self._controller.n,):
            raise ValueError(f"q: expected {self._controller.n} joint positions, got shape {q.shape}")
        xpos, xmat, jac = np.zeros(3), np.zeros(9), np.zeros(6 * self._controller.n)
        if self._lib.tr_chain_kinematics(self._sp, _ptr(q), _ptr(xpos), _ptr(xmat), _ptr(jac)) != 0:
            raise RuntimeError("tr_chain_kinematics: the chain's revolute joints are not the controller's")
        return xpos, xmat.reshape(3, 3), jac.reshape(6, -1)

    def compute(self) -> np.ndarray:
        """One tick without stepping (filter, then the law), as ``controller.compute()``; ``tau [n]`` copy."""
        if self._lib.tr_compute(self._m, self._d, self._sp) != 0:
            raise RuntimeError("tr_compute: bad controller state")
        return self._controller._tau_prev.copy()

    def law(self, rate_limit: bool = True) -> np.ndarray:
        """The law alone on the current state (no filter step); ``tau [n]`` copy."""
        if self._lib.tr_law(self._m, self._d, self._sp, int(rate_limit)) != 0:
            raise RuntimeError("tr_law: bad controller state")
        return self._controller._tau_prev.copy()

    def run(self, n_ticks: int, zero_ctrl: bool = False) -> tuple[int, bool, int]:
        """``n_ticks`` of tick + physics step. Returns ``(ticks done, torques zeroed, new-warning bitmask)``;
        the loop stops after the first tick that raised a MuJoCo warning."""
        if self._lib.tr_control_loop(self._m, self._d, self._sp, int(n_ticks), int(zero_ctrl), self._outp):
            raise RuntimeError("tr_control_loop: bad arguments")
        out = self._out
        return int(out[0]), bool(out[1]), int(out[2])
