"""Cost of one policy step (100 physics ticks with the 1 kHz impedance controller) against bare physics.

Prints one JSON line: for each kinematics backend (MuJoCo's site pose and ``mj_jacSite``; the exported
pytorch-kinematics chain) and control loop (``native``: the whole step in one C call,
:mod:`torchrl_residual.envs.robot.native`; ``python``: the per-tick NumPy law, as composer's
``before_substep`` runs it) the median wall time of a policy step (law + MuJoCo step in dm_control's legacy
order ``mj_step2`` + ``mj_step1``), the median of 100 bare ``mj_step`` calls from the same states with their
torques held, their ratio (the targets: at most 1.5 for the default backend and loop, at most 1.15 for the
chain's native loop, and that within 1.1 of MuJoCo's native loop), the per-tick cost of the Python law
alone, the task's reward on NumPy and on torch, and, when the TorchRL env builds, the median of one full
``env.step`` per loop. Loops and bare steps are timed interleaved, rep by rep, from the same states (the
machine is shared and noisy). The backends are timed in free space (the arm above the board) and with the
red shape pressed into the pocket (contacts make ``mj_step`` dearer). One torch thread.

    .venv/bin/python benchmarks/env_step.py [--reps 100] [--no-env]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from dm_control import mjcf  # noqa: E402

from torchrl_residual import geometry as geo  # noqa: E402
from torchrl_residual.envs.robot import panda as P  # noqa: E402
from torchrl_residual.envs.robot.controller import (  # noqa: E402
    BACKENDS,
    DEFAULT_BACKEND,
    DEFAULT_LOOP,
    LOOPS,
    CartesianImpedanceController,
)
from torchrl_residual.envs.robot.gains import ImpedanceGains  # noqa: E402
from torchrl_residual.envs.robot.kinematics import solve_ik  # noqa: E402
from torchrl_residual.envs.scene.board import build_arena  # noqa: E402

TICKS = 100


def _scene(scenario: str):
    """Physics, a controller-ready start and the set-point to wiggle around (world ``[7]``).

    ``free``: the home configuration above the board, no contacts. ``insertion``: the red shape pressed into
    the pocket, 1 mm off and 2 degrees rotated, touching walls and plate (the contact-rich end of an episode).
    """
    arena, panda, board = build_arena()
    physics = mjcf.Physics.from_mjcf_model(arena.mjcf_model)
    physics.data.qpos[:7] = P.HOME_QPOS
    physics.forward()
    if scenario == "free":
        return physics, None, panda.tcp_pose(physics)
    x_wt = torch.from_numpy(board.target_pose(physics))
    x_ie = torch.from_numpy(panda.grasp_pose(physics))
    half = np.radians(2.0) / 2
    x_ti = torch.tensor([0.001, 0.0, -0.003, np.cos(half), 0.0, 0.0, np.sin(half)], dtype=torch.float64)
    pressed = geo.pose_compose(geo.pose_compose(x_wt, x_ti), x_ie).numpy()
    above = pressed.copy()
    above[2] += 0.02
    q = solve_ik(physics, above, P.HOME_QPOS)
    physics.data.qpos[:7] = q
    physics.forward()
    return physics, q, pressed


def _python_loop(ctrl, m, d):
    for _ in range(TICKS):  # what composer does per tick: before_substep (the law), then physics.step()
        ctrl.compute(write_ctrl=True)
        mujoco.mj_step2(m, d)
        mujoco.mj_step1(m, d)


def bench_backend(backend: str, reps: int, scenario: str = "free") -> dict:
    """Median ms of a controlled policy step per loop and of 100 bare mj_step from the same states.

    Per rep, from the same start state: the native loop (``ctrl.run``, when available), the Python loop, then
    100 bare ``mj_step`` with the torques held, in that interleaved order; then the controlled trajectory
    goes on.
    """
    physics, q0, home = _scene(scenario)
    m, d = physics.model.ptr, physics.data.ptr
    gains = ImpedanceGains.low() if scenario == "free" else ImpedanceGains.high()
    ctrl = CartesianImpedanceController(m, d, gains, backend=backend, loop="native")
    loops = ["native", "python"] if ctrl.loop == "native" else ["python"]
    amplitude = 0.02 if scenario == "free" else 0.001
    if q0 is not None:  # push into the pocket for half a second first
        ctrl.reset(q0)
        ctrl.set_target(home)
        ctrl.run(500)
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.zeros(mujoco.mj_stateSize(m, spec))
    after = np.zeros_like(state)
    times = {loop: [] for loop in loops}
    bare, law, contacts = [], [], []
    for k in range(reps + 2):  # two warm-up reps
        target = home.copy()
        target[:3] += amplitude * np.array([np.cos(k), np.sin(k), 0.5 * np.sin(2 * k)])  # keep it moving
        ctrl.set_target(target)
        mujoco.mj_getState(m, d, state, spec)
        saved = ctrl.setpoint, ctrl._tau_prev.copy()
        for loop in loops:
            mujoco.mj_setState(m, d, state, spec)
            mujoco.mj_forward(m, d)
            ctrl._p_des[:], ctrl._q_des[:], ctrl._tau_prev[:] = saved[0][:3], saved[0][3:], saved[1]
            t0 = time.perf_counter()
            if loop == "native":
                ctrl.run(TICKS)
            else:
                _python_loop(ctrl, m, d)
            t1 = time.perf_counter()
            if k >= 2:
                times[loop].append((t1 - t0) * 1e3)
        mujoco.mj_getState(m, d, after, spec)
        t2 = time.perf_counter()
        for _ in range(TICKS):
            ctrl.compute()
        t3 = time.perf_counter()
        mujoco.mj_setState(m, d, state, spec)  # same start state, its torques held (ctrl is in the state)
        t4 = time.perf_counter()
        for _ in range(TICKS):
            mujoco.mj_step(m, d)
        t5 = time.perf_counter()
        mujoco.mj_setState(m, d, after, spec)  # continue the controlled trajectory
        mujoco.mj_forward(m, d)
        if k >= 2:
            contacts.append(d.ncon)
            law.append((t3 - t2) * 1e6 / TICKS)
            bare.append((t5 - t4) * 1e3)
    b = statistics.median(bare)
    out = {
        "contacts_mean": round(float(np.mean(contacts)), 1),
        "bare_mj_step_x100_ms": round(b, 3),
        "python_law_us_per_tick": round(statistics.median(law), 2),
    }
    for loop in loops:
        c = statistics.median(times[loop])
        out[loop] = {"policy_step_ms": round(c, 3), "ratio": round(c / b, 3)}
    return out


def bench_env(reps: int) -> dict:
    """Median ms of one TorchRL ``env.step`` (set-point + 100 ticks + observations + reward) per loop, the
    envs stepped interleaved."""
    from torchrl_residual.envs import make_env

    envs = {loop: make_env(seed=0, control_loop=loop) for loop in LOOPS}
    tds = {loop: env.reset() for loop, env in envs.items()}
    times = {loop: [] for loop in envs}
    for k in range(reps + 2):
        for loop, env in envs.items():
            td = tds[loop]
            td["action"] = td["ee_pose"].clone()
            t0 = time.perf_counter()
            out = env.step(td)
            t1 = time.perf_counter()
            tds[loop] = out["next"].clone() if not out["next", "done"].any() else env.reset()
            if k >= 2:
                times[loop].append((t1 - t0) * 1e3)
    result = {}
    for loop, env in envs.items():
        result[loop] = {
            "env_step_ms": round(statistics.median(times[loop]), 3),
            "loop_in_use": env.task.controller.loop,
        }
        env.close()
    return result


def bench_reward(reps: int) -> dict:
    """Median µs of the task's per-step reward, ``pose_reward`` on one ``[7]`` pose: NumPy (MuJoCo's
    quaternion difference, what the task runs) against torch (``geometry.quat_angle``)."""
    from torchrl_residual.envs.scene.task import pose_reward

    pose = np.array([0.01, -0.02, 0.03, 0.995, 0.0998, 0.0, 0.0])
    goal = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    inputs = {"numpy": (pose, goal), "torch": (torch.from_numpy(pose), torch.from_numpy(goal))}
    out = {}
    for name, (x, g) in inputs.items():
        times = []
        for _ in range(reps + 2):
            t0 = time.perf_counter()
            float(pose_reward(x, g, 100.0, 50.0))
            times.append((time.perf_counter() - t0) * 1e6)
        out[f"{name}_us"] = round(statistics.median(times[2:]), 2)
    return out


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=100, help="policy steps timed per backend")
    parser.add_argument("--no-env", action="store_true", help="skip the full TorchRL env step")
    args = parser.parse_args()
    torch.set_num_threads(1)
    result = {
        "ticks_per_policy_step": TICKS,
        "default_backend": DEFAULT_BACKEND,
        "default_loop": DEFAULT_LOOP,
        "torch_threads": 1,
    }
    for backend in BACKENDS:
        result[backend] = bench_backend(
            backend, args.reps if backend == "mujoco" else max(5, args.reps // 10)
        )
    result["insertion_contacts"] = {
        backend: bench_backend(
            backend, args.reps if backend == "mujoco" else max(5, args.reps // 10), "insertion"
        )
        for backend in BACKENDS
    }
    result["reward"] = bench_reward(args.reps)
    if not args.no_env:
        try:
            env = bench_env(args.reps)
            bare = result["mujoco"]["bare_mj_step_x100_ms"]
            for r in env.values():
                r["ratio_to_bare"] = round(r["env_step_ms"] / bare, 3)
            result["env"] = env
        except Exception as err:  # the env is another module: report, do not hide the controller numbers
            result["env"] = {"error": f"{type(err).__name__}: {err}"}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
