"""Tests of the TorchRL env `make_env` / `UbongoEnv` (keys and flags of docs/design.md)."""

from __future__ import annotations

import functools

import numpy as np
import pytest
import torch
from tensordict.nn import TensorDictModule
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from torchrl_residual.envs import UbongoEnv, UbongoEnvConfig, make_env
from torchrl_residual.envs.robot.gains import ImpedanceGains


@pytest.fixture(scope="module")
def env():
    e = make_env(seed=0, max_steps=4)
    yield e
    e.close(raise_if_closed=False)


def _hold_policy():
    """Command the current end-effector pose (a valid pose, unlike the spec's random quaternions)."""
    return TensorDictModule(lambda x: x.clone(), in_keys=["ee_pose"], out_keys=["action"])


def test_specs_keys_and_dtypes(env):
    check_env_specs(env)
    obs = env.observation_spec
    assert obs["ee_pose"].dtype == obs["interest_pose"].dtype == torch.float32
    assert obs["ee_pose"].shape == obs["interest_pose"].shape == (7,)
    assert obs["step_count"].dtype == torch.int64 and obs["step_count"].shape == (1,)
    assert obs["success"].dtype == obs["unstable"].dtype == torch.bool
    assert env.action_spec.dtype == torch.float32 and env.action_spec.shape == (7,)
    cfg = env.config
    np.testing.assert_allclose(env.action_spec.space.low[:3], cfg.workspace.low)
    np.testing.assert_allclose(env.action_spec.space.high[:3], cfg.workspace.high)
    assert env.reward_spec.dtype == torch.float32
    assert set(env.full_done_spec.keys()) == {"done", "terminated", "truncated"}


def test_batched_specs():
    factory = functools.partial(make_env, max_steps=3)
    serial = SerialEnv(2, factory)
    try:
        check_env_specs(serial, seed=0)
    finally:
        serial.close(raise_if_closed=False)
    parallel = ParallelEnv(2, factory, mp_start_method="fork")
    try:
        check_env_specs(parallel, seed=0)
        td = parallel.rollout(4, _hold_policy(), break_when_any_done=False)
        assert td.shape == (2, 4)
        # both workers truncate at step 3 and auto-reset: step counts 1, 2, 3, then 1 again
        assert td["next", "step_count"][0].squeeze(-1).tolist() == [1, 2, 3, 1]
        assert td["next", "truncated"][:, 2].all() and not td["next", "terminated"].any()
        # seeded workers start differently
        assert (td["interest_pose"][0, 0] - td["interest_pose"][1, 0]).abs().max() > 1e-3
    finally:
        parallel.close(raise_if_closed=False)


def test_time_limit_truncates(env):
    td = env.rollout(10, _hold_policy())
    assert td.shape == (4,)  # max_steps=4
    assert td["next", "step_count"].squeeze(-1).tolist() == [1, 2, 3, 4]
    assert td["step_count"][0].item() == 0
    done, trunc, term = td["next", "done"], td["next", "truncated"], td["next", "terminated"]
    assert done[-1].item() and trunc[-1].item() and not term.any() and not done[:-1].any()
    assert not td["next", "success"].any() and not td["next", "unstable"].any()
    # the dense reward: about -(100 * 15 cm) at the start region
    assert (td["next", "reward"] < -10).all() and (td["next", "reward"] > -40).all()


def test_seeding_is_reproducible():
    a, b, c = make_env(seed=7), make_env(seed=7), make_env(seed=8)
    try:
        ra, rb, rc = a.reset(), b.reset(), c.reset()
        assert torch.equal(ra["interest_pose"], rb["interest_pose"])
        assert (ra["interest_pose"] - rc["interest_pose"]).abs().max() > 1e-3
        a.set_seed(8)
        assert torch.equal(a.reset()["interest_pose"], rc["interest_pose"])
    finally:
        for e in (a, b, c):
            e.close()


def test_attributes_for_the_nominal(env):
    grasp, goal = env.grasp_pose, env.goal_pose
    assert grasp.dtype == goal.dtype == torch.float32 and grasp.shape == goal.shape == (7,)
    assert goal.tolist() == [0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    true = torch.as_tensor(env.task.true_grasp, dtype=torch.float32)
    err = env.config.effects.grasp_position_error
    # the assumed grasp is the true one moved by the grasp error (in I)
    assert float((grasp[:3] - true[:3]).norm()) == pytest.approx(float(np.linalg.norm(err)), abs=2e-3)
    assert env.start_region == env.config.start_region


def test_make_env_overrides_and_errors():
    e = make_env(gains="high", reward={"w_p": 10.0}, render_kwargs={"height": 24, "width": 32})
    try:
        assert e.config.gains == ImpedanceGains.high()
        assert e.config.reward.w_p == 10.0 and e.config.reward.w_q == 50.0
        assert isinstance(e, UbongoEnv)
    finally:
        e.close()
    with pytest.raises(ValueError, match="bogus"):
        make_env(bogus=1)
    with pytest.raises(ValueError, match="w_p"):
        make_env({"reward": {"w_p": -1.0}})
    with pytest.raises(ValueError, match="config"):
        make_env(config=42)
    assert UbongoEnvConfig.from_dict({"max_steps": 4}) == make_env(max_steps=4, seed=0).config


def test_nan_action_raises(env):
    td = env.reset()
    td["action"] = torch.full((7,), float("nan"))
    with pytest.raises(ValueError, match="action"):
        env.step(td)


def test_blow_up_is_truncated_and_flagged(env):
    td = env.reset()
    td["action"] = td["ee_pose"].clone()
    td = env.step(td)
    last_reward = td["next", "reward"].clone()
    td = td["next"].clone()
    td["action"] = td["ee_pose"].clone()
    env.physics.data.qvel[:] = np.nan
    out = env.step(td)["next"]
    assert out["unstable"].item() and out["truncated"].item() and out["done"].item()
    assert not out["terminated"].item() and not out["success"].item()
    assert torch.equal(out["reward"], last_reward)  # no bonus for blowing up
    assert torch.isfinite(out["ee_pose"]).all()
    assert not env.reset()["unstable"].item()


def test_render_and_pixels():
    e = make_env(seed=0, from_pixels=True, max_steps=2, render_kwargs={"height": 48, "width": 64})
    try:
        frame = e.render()
        assert frame.dtype == torch.uint8 and frame.shape == (48, 64, 3)
        assert frame.float().std() > 5.0  # a real image, not a constant
        td = e.rollout(2, _hold_policy())
        assert td["next", "pixels"].shape == (2, 48, 64, 3) and td["pixels"].dtype == torch.uint8
        check_env_specs(e)
    finally:
        e.close()


if __name__ == "__main__":
    pytest.main([__file__, "-q"])


def test_nominal_planner_reaches_the_goal_through_the_grasp(env):
    from torchrl_residual import geometry as geo
    from torchrl_residual.envs.tools.nominal_check import NominalPlanner

    planner = NominalPlanner.from_demonstrations(grasp=env.grasp_pose, max_steps=100, nominal_steps=80)
    z = planner.phases()
    assert z[0] == 0.0 and z[40] == 0.5 and (z[80:] == 1.0).all()
    starts = torch.tensor([[0.01, -0.02, 0.15], [-0.02, 0.01, 0.16]], dtype=torch.float64)
    plan = planner.plan(starts)  # [2, 100, 7] end-effector targets in T
    assert plan.shape == (2, 100, 7)
    interest = geo.pose_compose(plan, geo.pose_invert(planner.grasp).expand_as(plan))  # back to X_TI
    # conditioned on the start at z = 0 (1 mm observation noise), the demonstrations' goal at z = 1
    assert (interest[:, 0, :3] - starts).abs().max() < 2e-3
    assert interest[:, -1, :3].norm(dim=-1).max() < 3e-3
    assert torch.equal(plan[:, 80], plan[:, -1])  # holds after the nominal's end
    with pytest.raises(ValueError, match="nominal_steps"):
        NominalPlanner(planner.promp, planner.orientation, planner.grasp, nominal_steps=0)


def test_save_strip(tmp_path):
    from torchrl_residual.envs.tools.video import save_strip

    frames = np.random.default_rng(0).integers(0, 255, size=(11, 24, 32, 3), dtype=np.uint8)
    idx = save_strip(frames, tmp_path / "strip.png")
    assert idx.tolist() == [0, 2, 5, 8, 10]
    assert (tmp_path / "strip.png").stat().st_size > 1000


def test_joint_speed_limit_flags_the_episode_unstable():
    """The qvel criterion reads the live joint velocities (a cached binding read stayed at 0)."""
    env = make_env(seed=0, unstable_qvel=1e-3)
    td = env.rollout(5, break_when_any_done=True)
    assert bool(td["next", "unstable"].any()) and bool(td["next", "truncated"][-1])
