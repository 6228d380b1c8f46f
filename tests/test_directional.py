"""The directional residual learner: its target on crafted episodes, learning on the toy env, config."""

from __future__ import annotations

import csv
import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded

from torchrl_residual.geometry import axis_angle_to_quat
from torchrl_residual.training import load_checkpoint, train, validate_config
from torchrl_residual.training.config import SACDirectionalConfig, TargetConfig
from torchrl_residual.training.directional import DirectionalTargets, directional_target, pose_error
from torchrl_residual.training.sac import SACDirectionalLearner

IDENTITY_Q = torch.tensor([1.0, 0, 0, 0])
MAX_DELTA = torch.tensor([0.01] * 3 + [0.1] * 3)
GAIN = torch.tensor([0.5] * 3 + [0.5] * 3)


def _pose(p, q=IDENTITY_Q):
    return torch.cat([torch.as_tensor(p, dtype=torch.float32), q])


def _episode(ee, setpoint, nominal, alpha, beta):
    """Arrays of directional_target for T steps: ee [T + 1] poses (the error's), the others [T]."""
    T = len(setpoint)
    return {
        "setpoint": torch.stack(setpoint),
        "ee": torch.stack(ee[:T]),
        "nominal": torch.stack(nominal),
        "alpha": torch.tensor(alpha, dtype=torch.float32).reshape(T, 1),
        "beta": torch.tensor(beta, dtype=torch.float32).reshape(T, 1),
    }, torch.stack(ee)


def test_target_with_the_nominal_kept_is_the_set_point_offset_plus_the_scaled_error():
    # alpha = beta = 1: the set-point was the nominal n plus 4 mm of residual in x (a = 0.4)
    n = _pose([0.0, 0.0, 0.1])
    ep, ee = _episode(
        ee=[_pose([-0.004, 0.002, 0.1]), _pose([-0.002, 0.002, 0.1]), _pose([-0.001, 0.001, 0.1])],
        setpoint=[_pose([0.004, 0.0, 0.1]), _pose([0.004, 0.0, 0.1])],
        nominal=[n, n],
        alpha=[1.0, 1.0],
        beta=[1.0, 1.0],
    )
    error = pose_error(n.expand(3, 7), ee)
    target, weight = directional_target(error, **ep, gain=GAIN, max_delta=MAX_DELTA, lead=1)
    # e_{t+1} = n - c_{t+1}: (0.002, -0.002, 0) at t = 0, (0.001, -0.001, 0) at t = 1 (the last pose)
    # a* = (0.004 + 0.5 e) / 0.01
    torch.testing.assert_close(target[0], torch.tensor([0.5, -0.1, 0.0, 0, 0, 0]))
    torch.testing.assert_close(target[1], torch.tensor([0.45, -0.05, 0.0, 0, 0, 0]))
    torch.testing.assert_close(weight, torch.ones(2))
    per_axis = torch.tensor([2.0, 0.5, 1.0, 1.0, 1.0, 1.0])  # G per axis: x corrected 4x as much as y
    target, _ = directional_target(error, **ep, gain=per_axis, max_delta=MAX_DELTA, lead=1)
    torch.testing.assert_close(target[0, :2], torch.tensor([0.8, -0.1]))  # (0.004 + 2 * 0.002) / 0.01


def test_target_without_the_nominal_starts_from_the_current_pose_and_beta_scales_it():
    # alpha = 0 (the residual acts alone): the set-point is c + beta dp; beta = 0.5, and one closed step
    c0, c1 = _pose([0.01, 0.0, 0.05]), _pose([0.012, 0.0, 0.05])
    ep, ee = _episode(
        ee=[c0, c1, c1],
        setpoint=[_pose([0.012, 0.0, 0.05]), _pose([0.02, 0.0, 0.05])],
        nominal=[_pose([0.5, 0.5, 0.5])] * 2,  # ignored where alpha = 0
        alpha=[0.0, 0.0],
        beta=[0.5, 0.0],
    )
    error = pose_error(_pose([0.0, 0.0, 0.05]).expand(3, 7), ee)
    target, weight = directional_target(error, **ep, gain=GAIN, max_delta=MAX_DELTA, lead=0)
    # t = 0: s* = 0.012 + 0.5 (0 - 0.01) = 0.007; dp = (0.007 - 0.01) / 0.5 = -0.006 -> a* = -0.6
    torch.testing.assert_close(target[0, :3], torch.tensor([-0.6, 0.0, 0.0]))
    assert weight.tolist() == [0.5, 0.0]  # beta = 0: the residual did not reach the env


def test_target_rotates_back_towards_the_reference_and_clips():
    theta = 0.04
    tilted = axis_angle_to_quat(torch.tensor([0.0, 0.0, theta]))  # the end-effector is turned by +theta
    ep, ee = _episode(
        ee=[_pose([0, 0, 0.1], tilted)] * 2,
        setpoint=[_pose([0, 0, 0.1])],
        nominal=[_pose([0, 0, 0.1])],
        alpha=[1.0],
        beta=[1.0],
    )
    error = pose_error(_pose([0, 0, 0.1]).expand(2, 7), ee)
    torch.testing.assert_close(error[0], torch.tensor([0.0, 0, 0, 0, 0, -theta]))
    target, _ = directional_target(error, **ep, gain=GAIN, max_delta=MAX_DELTA, lead=1)
    torch.testing.assert_close(target[0, 3:], torch.tensor([0.0, 0.0, -0.5 * theta / 0.1]))  # -0.2
    far = pose_error(_pose([0.1, 0, 0.1]).expand(2, 7), ee)  # 10 cm away: the target saturates at the box
    target, _ = directional_target(far, **ep, gain=GAIN, max_delta=MAX_DELTA, lead=1)
    assert target[0, 0] == 1.0


def test_the_error_is_the_interest_objects_to_its_goal_or_the_end_effectors():
    interest = [_pose([0.003, 0.0, 0.02]), _pose([0.001, 0.0, 0.01])]  # the interest object in T
    ee = [_pose([0.003, 0.0, 0.1]), _pose([0.001, 0.0, 0.09])]
    episode = TensorDict(
        {
            "interest_pose": interest[0].unsqueeze(0),
            "ee_pose": ee[0].unsqueeze(0),
            "nominal_pose": _pose([0.0, 0.0, 0.08]).unsqueeze(0),
            "next": {
                "interest_pose": interest[1].unsqueeze(0),
                "ee_pose": ee[1].unsqueeze(0),
                "nominal_pose": _pose([0.0, 0.0, 0.07]).unsqueeze(0),
            },
        },
        [1],
    )
    goal, ee_goal = _pose([0, 0, 0]), _pose([0, 0, 0.08])

    def error(reference, follow_nominal=()):
        cfg = TargetConfig(reference=reference, interest_offset="none", follow_nominal=list(follow_nominal))
        return DirectionalTargets(cfg, MAX_DELTA, goal, ee_goal).episode_error(episode)

    torch.testing.assert_close(
        error("interest_goal")[:, :3], torch.tensor([[-0.003, 0, -0.02], [-0.001, 0, -0.01]])
    )
    torch.testing.assert_close(
        error("ee_goal")[:, :3], torch.tensor([[-0.003, 0, -0.02], [-0.001, 0, -0.01]])
    )
    torch.testing.assert_close(
        error("ee_nominal")[:, :3], torch.tensor([[-0.003, 0, -0.02], [-0.001, 0, -0.02]])
    )
    # the default: z aims at the nominal's height (its descent), x and y at the goal
    assert TargetConfig().follow_nominal == ["z"]
    torch.testing.assert_close(
        error("interest_goal", ["z"])[:, :3], torch.tensor([[-0.003, 0, -0.02], [-0.001, 0, -0.02]])
    )
    torch.testing.assert_close(
        error("ee_goal", ["x", "z"])[:, :3], torch.tensor([[-0.003, 0, -0.02], [-0.001, 0, -0.02]])
    )
    torch.testing.assert_close(error("interest_goal", ["z"])[:, 3:], error("interest_goal")[:, 3:])
    store = DirectionalTargets(
        TargetConfig(gain=0.5, response=[0.25, 0.5, 1, 1, 1, 1], interest_offset="none"),
        MAX_DELTA,
        goal,
        ee_goal,
    )
    torch.testing.assert_close(store.gain, torch.tensor([2.0, 1.0, 0.5, 0.5, 0.5, 0.5]))  # G = L / response
    # with an estimated offset the error is the corrected pose's: 1 mm further along x, yawed 90 degrees
    store = DirectionalTargets(
        TargetConfig(follow_nominal=[]), MAX_DELTA, goal, ee_goal, reward_model=lambda pose: pose[..., 0]
    )
    store.offset = torch.tensor([0.001, 0.0, 0.0, 0.0, 0.0, math.pi / 2])
    corrected = store.episode_error(episode)
    torch.testing.assert_close(corrected[:, :3], torch.tensor([[-0.004, 0, -0.02], [-0.002, 0, -0.01]]))
    torch.testing.assert_close(corrected[:, 3:], torch.tensor([[0, 0, -math.pi / 2]] * 2))


def test_targets_are_stored_per_finished_episode_across_collector_batches():
    fixed = {"lead": 5, "response": [0.24, 0.57, 0.49, 0.1, 0.17, 0.17]}
    cfg = TargetConfig(keep_episodes=2, interest_offset="none", **fixed)
    store = DirectionalTargets(cfg, MAX_DELTA, _pose([0, 0, 0]), _pose([0, 0, 0.1]))

    def batch(T, done_at):
        done = torch.zeros(T, 1, dtype=torch.bool)
        for i in done_at:
            done[i] = True
        poses = _pose([0, 0, 0.1]).expand(T, 7)
        return TensorDict(
            {
                "observation": torch.arange(T, dtype=torch.float32).unsqueeze(-1),
                "ee_pose": poses,
                "interest_pose": poses,
                "nominal_pose": poses,
                "alpha": torch.ones(T, 1),
                "beta": torch.ones(T, 1),
                "next": {
                    "ee_pose": poses,
                    "interest_pose": poses,
                    "nominal_pose": poses,
                    "env_action": poses,
                    "done": done,
                },
            },
            [T],
        )

    assert store.add(batch(5, [])) == 0 and len(store) == 0 and store.open.shape[0] == 5
    assert store.add(batch(5, [2, 4])) == 2  # the first episode had 8 steps, the second 2
    assert [e.shape[0] for e in store.episodes] == [8, 2] and store.open is None
    store.add(batch(3, [2]))
    assert [e.shape[0] for e in store.episodes] == [2, 3]  # keep_episodes = 2: the oldest left
    restored = DirectionalTargets(cfg, MAX_DELTA, _pose([0, 0, 0]), _pose([0, 0, 0.1]))
    restored.load_state_dict(store.state_dict())
    assert len(restored) == 5 and restored.sample(4).shape == (4,)


def test_sac_actor_term_pulls_the_mean_towards_the_targets():
    torch.manual_seed(0)
    cfg = SACDirectionalConfig(weight=100.0, batch_size=32, init_random_frames=0, buffer_size=1000,
                               target=TargetConfig(interest_offset="none"))  # fmt: skip
    spec, goal = Bounded(-1.0, 1.0, shape=(6,)), _pose([0, 0, 0])
    learner = SACDirectionalLearner(cfg, 3, spec, MAX_DELTA, goal, goal)
    obs = torch.randn(64, 3)
    target = torch.full((64, 6), 0.5)
    episode = TensorDict(observation=obs, target=target, weight=torch.ones(64), batch_size=[64])
    learner.targets.load_state_dict({"episodes": [episode]})
    replay = TensorDict(
        {
            "observation": obs,
            "action": torch.zeros(64, 6),
            "next": {
                "observation": obs,
                "reward": torch.zeros(64, 1),
                "done": torch.zeros(64, 1, dtype=torch.bool),
                "terminated": torch.zeros(64, 1, dtype=torch.bool),
            },
        },
        [64],
    )
    learner.replay.extend(replay)

    def mean_action():
        return torch.tanh(learner.actor.module[0](TensorDict(observation=obs, batch_size=[64]))["loc"]).mean()

    before = mean_action()
    for _ in range(50):
        out = learner.update(learner.replay.sample())
    assert torch.isfinite(out["loss_directional"]) and abs(before) < 0.01
    assert mean_action() > 0.3  # towards 0.5, against SAC's own pull (no reward signal here)


TOY = [
    "env=toy",
    "+env.config.bias=[0.004,-0.004,0.0]",  # a systematic 5.7 mm tracking error the nominal does not know
    "env.config.goal_tolerance=0.003",
    "logger=none",
    "progress=false",
    "residual.nominal_steps=15",
    "adaptation=always",
    "agent.target.lead=2",  # the toy closes half its pose error per step: 75 % two steps after a step
    "agent.target.response=[0.75,0.75,0.75,0.75,0.75,0.75]",
    "eval.episodes=5",
    "eval.every_frames=100",
    "checkpoint.every_frames=0",
]


def _cfg(*overrides):
    from test_training import _cfg as compose

    return compose(*overrides)


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_learns_the_toy_tracking_error_within_a_few_episodes(tmp_path):
    summary = train(_cfg("agent=directional", *TOY, "total_frames=300"), tmp_path)
    rows = _rows(tmp_path / "metrics.csv")
    assert float(rows[0]["eval/success_rate"]) == 0.0  # the nominal misses by the bias
    assert summary["eval/success_rate"] >= 0.8 and summary["episodes"] <= 20
    assert float(rows[-1]["train/stored_targets"]) > 0


@pytest.mark.parametrize("scale, inserts", [(1.0, True), (-1.0, False), (0.01, False)])
def test_the_default_learner_is_sac_steered_by_the_directional_term(tmp_path, monkeypatch, scale, inserts):
    """The default (no agent= override) learns the toy's tracking error within a few episodes through
    SACLoss plus the directional term; with the term's sign flipped or its gain 100 times too small the
    same budget fails."""
    from torchrl_residual.training import targets

    plain = targets.directional_target

    def scaled(error, *args, **kwargs):
        return plain(scale * error, *args, **kwargs)

    monkeypatch.setattr(targets, "directional_target", scaled)
    summary = train(_cfg(*TOY, "total_frames=300"), tmp_path)
    rows = _rows(tmp_path / "metrics.csv")
    assert summary["agent"] == "sac_directional" and float(rows[-1]["train/updates"]) > 0
    assert float(rows[0]["eval/success_rate"]) == 0.0  # the nominal misses by the bias
    if inserts:
        assert summary["eval/success_rate"] >= 0.8 and summary["episodes"] <= 20
    else:
        assert summary["best/success_rate"] <= 0.4


def test_the_default_learner_gives_the_same_first_evaluations_for_the_same_seed(tmp_path):
    fewer = "agent.updates_per_frame=0.25"  # the same comparison, cheaper
    a = train(_cfg(*TOY, "total_frames=200", "seed=2", fewer), tmp_path / "a")
    b = train(_cfg(*TOY, "total_frames=200", "seed=2", fewer), tmp_path / "b")
    assert _rows(tmp_path / "a" / "metrics.csv") == _rows(tmp_path / "b" / "metrics.csv")
    assert a["eval/return"] == b["eval/return"] and a["agent"] == "sac_directional"


def test_same_seed_same_run(tmp_path):
    fewer = "agent.updates_per_episode=20"  # the same comparison, cheaper
    a = train(_cfg("agent=directional", *TOY, "total_frames=200", "seed=2", fewer), tmp_path / "a")
    b = train(_cfg("agent=directional", *TOY, "total_frames=200", "seed=2", fewer), tmp_path / "b")
    ra, rb = _rows(tmp_path / "a" / "metrics.csv"), _rows(tmp_path / "b" / "metrics.csv")
    assert ra == rb and a["eval/return"] == b["eval/return"]
    assert ra[-1]["train/loss_directional"] not in ("", None)


def test_resume_continues_the_learner_and_its_targets(tmp_path):
    toy = ["agent=directional", *TOY, "agent.updates_per_episode=20", "checkpoint.every_frames=100"]
    first = train(_cfg(*toy, "total_frames=200"), tmp_path)
    assert first["frames"] == 200
    state = load_checkpoint(tmp_path / "checkpoint.pt")
    assert len(state["learner"]["targets"]["episodes"]) > 0
    resumed = train(_cfg(*toy, "total_frames=400", "resume=true"), tmp_path)
    rows = _rows(tmp_path / "metrics.csv")
    frames = [int(r["frames"]) for r in rows]
    assert frames == sorted(set(frames)) and frames[0] == 0 and frames[-1] == 400
    assert resumed["episodes"] > first["episodes"]
    # the restored targets grow on: a learner restarted empty would hold only the new episodes' targets
    stored = {int(r["frames"]): float(r["train/stored_targets"]) for r in rows if r["train/stored_targets"]}
    assert stored[300] > stored[200] and stored[400] >= stored[300]
    # the restored policy goes on succeeding (the toy's evaluations dip by a start or two between refits)
    assert max(float(r["eval/success_rate"]) for r in rows if int(r["frames"]) > 200) >= 0.8


@pytest.mark.parametrize(
    "override, key",
    [
        ("agent.target.gain=0", "agent.target.gain"),
        ("agent.target.response=[1,1,1]", "agent.target.response"),
        ("agent.target.response=[1,1,1,1,1,0]", "agent.target.response"),
        ("agent.target.lead=-1", "agent.target.lead"),
        ("agent.target.reference=goal", "agent.target.reference"),
        ("agent.target.keep_episodes=0", "agent.target.keep_episodes"),
        ("agent.target.interest_offset=yes", "agent.target.interest_offset"),
        ("agent.target.follow_nominal=[w]", "agent.target.follow_nominal"),
        ("agent.target.follow_nominal=[z,z]", "agent.target.follow_nominal"),
        ("agent.noise=-0.1", "agent.noise"),
        ("agent.hidden=[]", "agent.hidden"),
        ("agent.lr=0", "agent.lr"),
    ],
)
def test_bad_values_name_the_key(override, key):
    with pytest.raises(ValueError, match=f"^{key}:"):
        validate_config(_cfg("agent=directional", override))


def test_sac_directional_config_extends_the_papers_sac():
    cfg = validate_config(_cfg("agent=sac_directional"))
    assert cfg.agent.gamma == 0.99 and cfg.agent.tau == 0.005 and cfg.agent.hidden == [128, 128]
    assert cfg.agent.weight == 1000.0 and cfg.agent.lr == 1e-3 and cfg.agent.fixed_alpha
    assert cfg.agent.target.lead == "estimate" and cfg.agent.target.response == "estimate"  # self-calibrated
    assert math.isclose(cfg.agent.target.gain, 1.0)
    assert cfg.residual.obs_position_scale == [0.002, 0.002, 0.01]  # the lateral axes in 2 mm units
    with pytest.raises(ValueError, match=r"^agent\.weight:"):
        validate_config(_cfg("agent=sac_directional", "agent.weight=-1"))


def test_the_offset_fit_recovers_a_grasp_error_from_the_papers_reward():
    from torchrl_residual.envs.scene.task import pose_reward
    from torchrl_residual.geometry import pose_compose
    from torchrl_residual.training.offset import fit_interest_offset, offset_pose

    torch.manual_seed(0)
    goal = _pose([0, 0, 0]).double()
    N = 200  # poses around the goal: millimetres and a few degrees off, as near an insertion
    observed = torch.cat(
        [torch.randn(N, 3) * 0.005, axis_angle_to_quat(torch.randn(N, 3) * 0.03)], -1
    ).double()
    truth = torch.tensor([0.001, -0.0005, 0.0, 0.0, 0.0, math.radians(1.0)], dtype=torch.float64)
    true_pose = pose_compose(observed, offset_pose(truth).expand(N, 7))

    def reward_model(pose):
        return pose_reward(pose, goal, 100.0, 50.0)

    v, rms = fit_interest_offset(observed, reward_model(true_pose), reward_model)
    torch.testing.assert_close(v, truth, atol=1e-6, rtol=0)  # 1 micrometre, 6e-5 degrees
    assert rms < 1e-6
    # a reward that does not depend on the pose leaves the estimate where it started
    flat, _ = fit_interest_offset(observed, torch.zeros(N, dtype=torch.float64), lambda p: p[..., 0] * 0)
    assert torch.equal(flat, torch.zeros(6, dtype=torch.float64))
    with pytest.raises(ValueError, match="^observed, reward:"):
        fit_interest_offset(observed[:, :3], torch.zeros(N), reward_model)


GRASP_ERROR = "+env.config.interest_offset=[0.004,-0.004,0.0,1.0,0.0,0.0,0.0]"


@pytest.mark.parametrize("estimate", ["none", "from_reward"])
def test_learns_an_unobserved_grasp_error_only_from_the_reward(tmp_path, estimate):
    # The toy's observed interest pose is 5.7 mm from the one it rewards and terminates on (tolerance
    # 3 mm): the error the targets see is zero at a miss, unless the offset is fit to the rewards.
    cfg = _cfg("agent=directional", *TOY[:1], *TOY[2:], GRASP_ERROR, "total_frames=300",
               f"agent.target.interest_offset={estimate}")  # fmt: skip
    summary = train(cfg, tmp_path)
    rows = _rows(tmp_path / "metrics.csv")
    assert float(rows[0]["eval/success_rate"]) == 0.0
    if estimate == "none":
        assert summary["eval/success_rate"] == 0.0 and "train/offset_x_mm" not in rows[-1]
    else:
        assert summary["eval/success_rate"] >= 0.8
        assert abs(float(rows[-1]["train/offset_x_mm"]) - 4.0) < 0.1
        assert abs(float(rows[-1]["train/offset_y_mm"]) + 4.0) < 0.1


def test_the_offset_needs_the_envs_reward_model_and_the_interest_reference():
    with pytest.raises(ValueError, match="^agent.target.interest_offset:"):
        DirectionalTargets(TargetConfig(interest_offset="from_reward"), MAX_DELTA, _pose([0, 0, 0]),
                           _pose([0, 0, 0]))  # fmt: skip
    with pytest.raises(ValueError, match=r"^agent\.target\.interest_offset:"):
        validate_config(_cfg("agent=directional", "agent.target.interest_offset=from_reward",
                             "agent.target.reference=ee_goal"))  # fmt: skip


def test_the_store_fits_the_offset_to_its_episodes_rewards_and_skips_unstable_steps():
    from torchrl_residual.geometry import pose_compose
    from torchrl_residual.training.offset import offset_pose

    torch.manual_seed(1)
    T = 30
    truth = torch.tensor([0.002, 0.001, -0.001, 0.0, 0.0, 0.0])

    def reward_model(pose):  # the paper's position term: its signs flip around the goal
        return -100.0 * pose[..., :3].abs().sum(-1)

    interest = torch.cat([torch.randn(T, 3) * 0.004, IDENTITY_Q.expand(T, 4)], -1)  # observed [T, 7]
    reward = reward_model(pose_compose(interest, offset_pose(truth).expand(T, 7)))  # of the true pose
    unstable = torch.zeros(T, 1, dtype=torch.bool)
    unstable[7] = True
    reward[7] = -1e3  # an unstable step's reward says nothing about the pose
    done = torch.zeros(T, 1, dtype=torch.bool)
    done[-1] = True
    poses = _pose([0, 0, 0.1]).expand(T, 7)
    batch = TensorDict(
        {
            "observation": torch.zeros(T, 1), "ee_pose": poses, "interest_pose": interest,
            "nominal_pose": poses, "alpha": torch.ones(T, 1), "beta": torch.ones(T, 1),
            "next": {"ee_pose": poses, "interest_pose": interest, "nominal_pose": poses, "env_action": poses,
                     "done": done, "reward": reward.unsqueeze(-1), "unstable": unstable},
        },
        [T],
    )  # fmt: skip
    store = DirectionalTargets(TargetConfig(), MAX_DELTA, _pose([0, 0, 0]), _pose([0, 0, 0.1]), reward_model)
    assert store.add(batch) == 1
    torch.testing.assert_close(store.offset, truth, atol=1e-6, rtol=0)
    assert store.metrics()["offset_x_mm"] == pytest.approx(2.0, abs=1e-3) and store.offset_rms < 1e-4
    restored = DirectionalTargets(
        TargetConfig(), MAX_DELTA, _pose([0, 0, 0]), _pose([0, 0, 0.1]), reward_model
    )
    restored.load_state_dict(store.state_dict())
    torch.testing.assert_close(restored.offset, store.offset)
    assert len(restored.raw) == 1
