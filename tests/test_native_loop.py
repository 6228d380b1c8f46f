"""Tests of the native (C) 1 kHz impedance loop (paper Sec. III-A): same torques and the same episodes as the
Python per-tick path, the build cache and the fallback without a compiler, input validation."""

from __future__ import annotations

import warnings

import mujoco
import numpy as np
import pytest
import torch
from dm_control import composer, mjcf

from torchrl_residual import geometry as geo
from torchrl_residual.envs import UbongoEnvConfig, UbongoInsertion
from torchrl_residual.envs.environment import UbongoEnvironment
from torchrl_residual.envs.robot import native
from torchrl_residual.envs.robot import panda as P
from torchrl_residual.envs.robot.controller import CartesianImpedanceController
from torchrl_residual.envs.robot.gains import ImpedanceGains
from torchrl_residual.envs.robot.kinematics import solve_ik
from torchrl_residual.envs.scene.board import build_arena

needs_native = pytest.mark.skipif(
    not native.native_available(), reason=f"no native loop: {native.build_error()}"
)


@pytest.fixture(scope="module")
def base_physics():
    arena, _, _ = build_arena()
    return mjcf.Physics.from_mjcf_model(arena.mjcf_model)


def _physics(base):
    ph = base.copy(share_model=False)
    ph.data.qpos[:7] = P.HOME_QPOS
    ph.data.qvel[:] = 0.0
    ph.forward()
    return ph


def _controller(ph, gains=None, **kw):
    return CartesianImpedanceController(ph.model.ptr, ph.data.ptr, gains, **kw)


# -------------------------------------------------------------------------------- the law
@needs_native
@pytest.mark.parametrize("limited", [False, True])
def test_native_tick_equals_python_tick_on_random_states(base_physics, limited):
    """Filter step + law from the same state: same torques (1e-9 N·m) and the same filtered set-point; without
    limits the raw law is compared, with the Panda's rate and torque limits the clipped one."""
    ph = _physics(base_physics)
    m, d = ph.model.ptr, ph.data.ptr
    gains = ImpedanceGains.high() if limited else ImpedanceGains.high(max_torque_rate=float("inf"))
    limits = None if limited else np.full(7, 1e9)
    ctrl = _controller(ph, gains, torque_limits=limits)
    assert ctrl.loop == "native" and ctrl.block_ids  # the unmodelled block wrench is part of the law
    rng = np.random.default_rng(0)
    worst, raw = 0.0, 0.0
    for _ in range(25):
        d.qpos[:7] = P.HOME_QPOS + rng.normal(0.0, 0.3, 7)
        d.qvel[:7] = rng.normal(0.0, 1.0, 7)
        mujoco.mj_forward(m, d)
        ctrl.reset(P.HOME_QPOS + rng.normal(0.0, 0.1, 7))
        target = ctrl.tcp_pose()
        target[:3] += rng.normal(0.0, 0.05, 3)
        target[3:] = geo.quat_multiply(
            geo.axis_angle_to_quat(torch.from_numpy(rng.normal(0.0, 0.3, 3))), torch.from_numpy(target[3:])
        ).numpy()
        ctrl.set_target(target)
        for _ in range(3):  # a few ticks so the filter and the rate limiter have moved
            ctrl.compute()
        state = ctrl.setpoint, ctrl._tau_prev.copy()
        tau_py, sp_py = ctrl.compute(), ctrl.setpoint
        ctrl._p_des[:], ctrl._q_des[:] = state[0][:3], state[0][3:]
        ctrl._tau_prev[:] = state[1]
        tau_c = ctrl._native.compute()
        np.testing.assert_allclose(ctrl.setpoint, sp_py, rtol=0, atol=1e-12)
        worst = max(worst, float(np.abs(tau_c - tau_py).max()))
        raw = max(raw, float(np.abs(tau_py).max()))
    assert worst < 1e-9
    assert raw > (1.0 if limited else 10.0)  # torques large enough for the comparison to mean something


@needs_native
@pytest.mark.parametrize("scenario", ["free", "contact"])
def test_native_run_follows_the_python_run(base_physics, scenario):
    """``run(500)`` natively and in Python from the same state: same joint trajectory end (1e-9 rad)."""
    finals = []
    for loop in ("python", "native"):
        ph = _physics(base_physics)
        ctrl = _controller(ph, ImpedanceGains.high(), loop=loop)
        assert ctrl.loop == loop
        target = ctrl.tcp_pose()
        target[2] -= 0.6 if scenario == "contact" else 0.03  # contact: down into the board
        ctrl.set_target(target)
        out = [ctrl.run(250), ctrl.run(250)]
        finals.append((ph.data.qpos.copy(), ph.data.qvel.copy(), ph.data.ncon, out))
    (q_py, v_py, n_py, out_py), (q_c, v_c, n_c, out_c) = finals
    assert out_py == out_c == [(250, False, 0), (250, False, 0)]
    np.testing.assert_allclose(q_c, q_py, rtol=0, atol=1e-9)
    np.testing.assert_allclose(v_c, v_py, rtol=0, atol=1e-6)
    assert n_c == n_py and (n_c > 0) == (scenario == "contact")


# -------------------------------------------------------------------------------- episodes
def _env(cls, loop, **overrides):
    cfg = UbongoEnvConfig().replace(control_loop=loop, **overrides)
    env = cls(
        UbongoInsertion(cfg),
        random_state=7,
        strip_singleton_obs_buffer_dim=True,
        raise_exception_on_physics_error=False,
        recompile_mjcf_every_episode=False,
    )
    env.reset()
    return env


@pytest.fixture(scope="module")
def env_pair():
    """The reference (plain composer.Environment, one before_substep per tick) and the native-loop env."""
    py = _env(composer.Environment, "python", gains="high", max_steps=6)
    nat = _env(UbongoEnvironment, "native", gains="high", max_steps=6)
    yield py, nat
    py.close()
    nat.close()


def _reset(env, seed=11):
    env.random_state.seed(seed)
    return env.reset()


def _episode(env, actions, setup=None):
    _reset(env)
    if setup is not None:
        setup(env)
    steps = [env.step(a) for a in actions]
    tcp = env.task._observe_ee_pose(env.physics)
    return steps, tcp, env.physics.data.ncon


def _same_episodes(a, b, tol=1e-6):
    (steps_a, tcp_a, _), (steps_b, tcp_b, _) = a, b
    assert [s.step_type for s in steps_a] == [s.step_type for s in steps_b]
    for sa, sb in zip(steps_a, steps_b):
        assert sa.reward == pytest.approx(sb.reward, abs=1e-6)
        assert sa.discount == sb.discount
        for key in ("success", "unstable", "step_count"):
            assert np.array_equal(sa.observation[key], sb.observation[key]), key
        np.testing.assert_allclose(sa.observation["ee_pose"], sb.observation["ee_pose"], rtol=0, atol=tol)
    assert np.abs(tcp_a[:3] - tcp_b[:3]).max() < tol
    assert float(geo.quat_angle(torch.from_numpy(tcp_a[3:]), torch.from_numpy(tcp_b[3:]))) < tol


@needs_native
def test_native_env_free_space_episode_equals_python_loop(env_pair):
    py, nat = env_pair
    assert py.task.controller.loop == "python"  # the reference: composer calls before_substep every tick
    assert nat.task.controller.loop == "native" and nat._native_step_ok()
    start = _reset(py).observation["ee_pose"]
    target = start.copy()
    target[:3] += [0.02, -0.01, -0.04]
    actions = [target] * 6
    a, b = _episode(py, actions), _episode(nat, actions)
    _same_episodes(a, b)
    assert a[0][-1].last() and not a[0][-1].observation["success"][0]  # truncated at max_steps
    assert np.linalg.norm(a[1][:3] - start[:3]) > 0.02  # it did move
    assert a[2] == b[2] == 0  # free space


def _pressed_into_pocket(env):
    """Arm placed by IK with the red shape 2 mm above its inserted pose (touching walls soon)."""
    task, physics = env.task, env.physics
    above = torch.tensor([0.0005, 0.0, 0.002, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)
    tcp_world = geo.pose_compose(
        geo.pose_compose(torch.from_numpy(task.target_frame), above), torch.from_numpy(task.true_grasp)
    )
    joints = physics.bind(task.panda.joints)
    q = solve_ik(physics, tcp_world.numpy(), joints.qpos.copy())
    joints.qpos[:] = q
    joints.qvel[:] = 0.0
    physics.forward()
    task.controller.reset(q)


@needs_native
def test_native_env_contact_episode_equals_python_loop(env_pair):
    py, nat = env_pair
    pressed = torch.tensor([0.0015, 0.0, -0.004, 1.0, 0.0, 0.0, 0.0], dtype=torch.float64)  # 4 mm into plate
    action = geo.pose_compose(pressed, torch.from_numpy(py.task.true_grasp)).numpy()  # TCP in T
    actions = [action] * 4
    a = _episode(py, actions, _pressed_into_pocket)
    b = _episode(nat, actions, _pressed_into_pocket)
    _same_episodes(a, b)
    assert a[2] > 0 and b[2] > 0  # in contact with the board


@needs_native
def test_native_env_blow_up_like_composer(env_pair):
    """NaN velocities: zero torques, MuJoCo's warning stops the step, the same truncation as composer's."""
    outs = []
    for env in env_pair:
        ts = _reset(env)
        hold = ts.observation["ee_pose"].copy()
        first = env.step(hold)
        env.physics.data.qvel[:] = np.nan
        ts = env.step(hold)
        task = env.task
        outs.append((first.reward, ts.step_type, ts.reward, ts.discount, task.unstable, task.step_count))
        assert ts.last() and env.task.unstable and not env.task.success
        assert env.task.get_reward(env.physics) == first.reward  # the last stable reward
        assert not env.reset().observation["unstable"][0]
    assert outs[0][1:] == outs[1][1:]
    assert outs[0][0] == pytest.approx(outs[1][0], abs=1e-9)


# -------------------------------------------------------------------------------- build and fallback
@needs_native
def test_build_is_cached_by_source_and_version(tmp_path, monkeypatch):
    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path))
    path = native._build()
    assert path.parent == tmp_path and path.name.startswith("impedance-") and path.suffix == ".so"
    mtime = path.stat().st_mtime_ns
    assert native._build() == path and path.stat().st_mtime_ns == mtime  # found, not rebuilt
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temporary file left behind


def test_fallback_without_compiler_warns_once(tmp_path, monkeypatch):
    monkeypatch.setenv(native.CACHE_ENV, str(tmp_path))
    monkeypatch.setattr(native, "_compiler", lambda: None)
    monkeypatch.setattr(native, "_tried", False)
    monkeypatch.setattr(native, "_lib", None)
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        assert native.load_library() is None
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.load_library() is None  # no second warning
    assert "no C compiler" in native.build_error()


def test_disabled_by_env_var_runs_the_python_loop(base_physics, monkeypatch):
    monkeypatch.setenv(native.DISABLE_ENV, "0")
    assert not native.native_available()
    ph = _physics(base_physics)
    ctrl = _controller(ph)
    assert ctrl.loop == "python"
    target = ctrl.tcp_pose()
    target[2] -= 0.01
    ctrl.set_target(target)
    assert ctrl.run(50) == (50, False, 0)
    assert ph.data.time == pytest.approx(0.05)
    env = _env(UbongoEnvironment, "native", max_steps=2)  # the env then takes composer's own step
    try:
        assert env.task.controller.loop == "python" and not env._native_step_ok()
        ts = env.step(env.task._observe_ee_pose(env.physics))
        assert int(ts.observation["step_count"][0]) == 1
    finally:
        env.close()


# -------------------------------------------------------------------------------- the exported chain
@needs_native
def test_the_exported_chain_gives_mujocos_and_pytorch_kinematics_pose_and_jacobian(base_physics):
    """On random joint configurations the C loop's chain kinematics equal MuJoCo's site pose and mj_jacSite,
    and pytorch-kinematics' own jacobian() and forward kinematics (the Python backend), to 1e-9."""
    ph = _physics(base_physics)
    ctrl = _controller(ph, backend="pytorch_kinematics")
    assert ctrl.loop == "native"
    m, d = ph.model.ptr, ph.data.ptr
    rng = np.random.default_rng(5)
    jacp, jacr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
    for _ in range(25):
        d.qpos[:7] = rng.uniform(P.JOINT_POSITION_LOWER, P.JOINT_POSITION_UPPER)
        mujoco.mj_forward(m, d)
        xpos, xmat, jac = ctrl._native.chain_kinematics(d.qpos[:7])
        mujoco.mj_jacSite(m, d, jacp, jacr, ctrl.site_id)
        np.testing.assert_allclose(xpos, d.site_xpos[ctrl.site_id], rtol=0, atol=1e-9)
        np.testing.assert_allclose(xmat.reshape(9), d.site_xmat[ctrl.site_id], rtol=0, atol=1e-9)
        np.testing.assert_allclose(jac, np.concatenate([jacp[:, :7], jacr[:, :7]]), rtol=0, atol=1e-9)
        np.testing.assert_allclose(ctrl.jacobian(), jac, rtol=0, atol=1e-9)  # pytorch-kinematics' jacobian()
        np.testing.assert_allclose(ctrl.tcp_pose()[:3], xpos, rtol=0, atol=1e-9)
    assert np.abs(jac).max() > 0.1  # a Jacobian, not zeros


@needs_native
@pytest.mark.parametrize("scenario", ["free", "contact"])
def test_both_backends_give_the_same_torques_tick_by_tick(base_physics, scenario):
    """An episode's worth of ticks (10 s in free space, a new set-point every 100; 3 s pressed into the
    board) from the same state under the chain (native loop) and under MuJoCo's kinematics, and the first 200
    ticks under the chain's Python loop: the same torque at every tick, to 1e-9 N m. (Pressed on at high
    gains, the two runs' 1e-15 rounding differences grow past 1e-9 after about 4 s of sliding contact, as
    any rounding difference does there; the low-gain env episode below stays within 1e-9.)"""
    torques = {}
    n = 10_000 if scenario == "free" else 3_000
    for backend, loop, ticks in (("mujoco", "native", n), ("pytorch_kinematics", "native", n),
                                 ("pytorch_kinematics", "python", 200)):  # fmt: skip
        ph = _physics(base_physics)
        ctrl = _controller(ph, ImpedanceGains.high(), backend=backend, loop=loop)
        assert ctrl.loop == loop
        start = ctrl.tcp_pose()
        out = []
        for k in range(ticks):
            if k % 100 == 0:  # a 10 Hz set-point: circling, and descending into the board for "contact"
                target = start.copy()
                w = k / n
                target[:3] += [
                    0.02 * np.cos(6 * w),
                    0.02 * np.sin(6 * w),
                    -(0.6 if scenario == "contact" else 0.03) * w,
                ]
                ctrl.set_target(target)
            assert ctrl.run(1) == (1, False, 0)
            out.append(ctrl._tau_prev.copy())
        torques[backend, loop] = np.stack(out)
        if backend == "mujoco":
            in_contact = ph.data.ncon > 0
    reference = torques["mujoco", "native"]
    np.testing.assert_allclose(torques["pytorch_kinematics", "native"], reference, rtol=0, atol=1e-9)
    np.testing.assert_allclose(torques["pytorch_kinematics", "python"], reference[:200], rtol=0, atol=1e-9)
    assert np.abs(reference).max() > 1.0 and in_contact == (scenario == "contact")


@needs_native
def test_an_env_episode_is_the_same_under_both_backends():
    """A whole low-gain episode of the env (100 policy steps, down onto the board) under both backends: the
    torques after every policy step and the joint positions agree to 1e-9."""
    from torchrl_residual.envs import UbongoEnv

    runs = []
    for backend in ("mujoco", "pytorch_kinematics"):
        env = UbongoEnv(UbongoEnvConfig(jacobian_backend=backend))
        env.set_seed(3)
        td = env.reset()
        start = td["ee_pose"].clone()
        ctrl, taus, qpos = env.task.controller, [], []
        for t in range(100):
            w = min(1.0, t / 60)
            action = start.clone()
            action[:3] = (1 - w) * start[:3] + w * torch.tensor([0.0, 0.0, 0.10])  # 10 cm above T's origin
            td = env.step(td.set("action", action))["next"].clone()
            taus.append(ctrl._tau_prev.copy())
            qpos.append(env.physics.data.qpos.copy())
        runs.append((np.stack(taus), np.stack(qpos), env.physics.data.ncon))
        env.close()
    (tau_mj, q_mj, n_mj), (tau_pk, q_pk, n_pk) = runs
    np.testing.assert_allclose(tau_pk, tau_mj, rtol=0, atol=1e-9)
    np.testing.assert_allclose(q_pk, q_mj, rtol=0, atol=1e-9)
    assert n_mj == n_pk and n_mj > 0  # it reached the board


def test_bad_inputs_raise_value_errors(base_physics, env_pair):
    ph = _physics(base_physics)
    with pytest.raises(ValueError, match="loop"):
        _controller(ph, loop="fast")
    ctrl = _controller(ph)
    for bad in (-1, 2.5, True):
        with pytest.raises(ValueError, match="n_ticks"):
            ctrl.run(bad)
    with pytest.raises(ValueError, match="control_loop"):
        UbongoEnvConfig(control_loop="fast")
    nat = env_pair[1]
    nat.reset()
    with pytest.raises(ValueError, match="action"):
        nat.step(np.full(7, np.nan))
    with pytest.raises(ValueError, match="action"):
        nat.step(np.zeros(3))


if __name__ == "__main__":
    pytest.main([__file__, "-q"])
