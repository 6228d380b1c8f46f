"""Tests of the task family: every task builds, fits its pocket, has its demonstrations, and its stiff
nominal inserts; bad names and missing demonstrations give errors that name the key."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from test_scene import _shifted, _World
from torchrl.envs.utils import check_env_specs

from torchrl_residual.demos import load_demonstrations, record_demonstrations
from torchrl_residual.demos.record import main as record_main
from torchrl_residual.envs import UbongoEnvConfig, make_env
from torchrl_residual.envs.scene.layout import SceneConfig
from torchrl_residual.envs.scene.tasks import (
    DEFAULT_TASK,
    TASKS,
    InsertionTask,
    get_task,
    task_demonstrations,
)
from torchrl_residual.envs.tools.nominal_check import run_nominal_check
from torchrl_residual.training.config import EnvSelection

NAMES = sorted(TASKS)


def test_the_family_has_four_different_tasks():
    assert len(TASKS) >= 4 and DEFAULT_TASK == "screw"
    scenes = {(t.scene.red_shape, t.scene.clearance, t.scene.board_position) for t in TASKS.values()}
    regions = {t.start_region for t in TASKS.values()}
    assert len(scenes) == len(TASKS) and len(regions) == len(TASKS)
    assert TASKS["tight"].scene.clearance == pytest.approx(0.001)
    assert TASKS["screw"].config() == UbongoEnvConfig()  # the default env


@pytest.mark.parametrize("name", NAMES)
def test_each_task_builds_and_passes_the_spec_check(name):
    env = make_env(task=name, seed=0)
    check_env_specs(env)
    assert env.config == TASKS[name].config()
    assert env.start_region == TASKS[name].start_region  # the resets draw from the task's region
    env.close()


@pytest.mark.parametrize("name", NAMES)
def test_each_pocket_fits_at_the_goal_with_the_clearance(name):
    world = _World(TASKS[name].scene)
    world.place(_shifted())
    assert world.distance(world.red, world.walls) > 0.0  # inserted: no wall touched
    c = TASKS[name].scene.clearance
    world.place(_shifted(dx=c + 0.0005))  # past the clearance: into a wall
    assert world.distance(world.red, world.walls) < 0.0


def test_the_mirror_image_does_not_enter_the_default_pocket():
    with pytest.raises(ValueError, match="could not be inserted"):
        SceneConfig(
            red_shape="screw_right", blue_shape="blue_frame_mirrored", green_shape="green_frame_mirrored"
        )


@pytest.mark.parametrize("name", NAMES)
def test_each_stiff_nominal_inserts(name):
    summary = run_nominal_check(episodes=2, gains="high", task=name)
    assert summary["success_rate"] == 1.0 and summary["unstable"] == 0
    assert summary["task"] == name


@pytest.mark.parametrize("name", NAMES)
def test_each_task_ships_demonstrations_of_its_start_region(name):
    path = task_demonstrations(name, record=False)
    demos = load_demonstrations(path)  # the existing validation
    assert len(demos) == 5
    recorded = record_demonstrations(5, seed=0, region=TASKS[name].start_region)
    for shipped, again in zip(demos, recorded):
        torch.testing.assert_close(shipped.position, again.position, atol=1e-12, rtol=0)


def test_record_cli_takes_a_task(tmp_path):
    out = tmp_path / "bar.npz"
    assert record_main(["--task", "bar", "--num-demos", "2", "--out", str(out)]) == 0
    demos = load_demonstrations(out)
    expected = record_demonstrations(2, seed=0, region=TASKS["bar"].start_region)
    np.testing.assert_allclose(demos[1].position.numpy(), expected[1].position.numpy())
    with pytest.raises(SystemExit):
        record_main(["--task", "nope", "--out", str(out)])


def test_an_unknown_task_names_the_key():
    with pytest.raises(ValueError, match=r"task: unknown task 'nope'; known tasks: \['bar'"):
        get_task("nope")
    with pytest.raises(ValueError, match="task: unknown task"):
        make_env(task="nope")
    assert EnvSelection(task="nope").check()[0][0] == "task"
    assert EnvSelection(name="toy", task="bar").check() == [("task", "is for env=ubongo only, got env=toy")]
    assert EnvSelection(task="bar").check() == []


def test_a_task_without_demonstrations_is_recorded_once_or_named(tmp_path, monkeypatch):
    monkeypatch.setenv("TORCHRL_RESIDUAL_CACHE", str(tmp_path))
    task = InsertionTask("wide", "the screw at 3 mm", SceneConfig(clearance=0.003), demos=None)
    monkeypatch.setitem(TASKS, "wide", task)
    with pytest.raises(ValueError, match=r"env.task: task 'wide' has no demonstrations.*--task wide"):
        task_demonstrations("wide", record=False, key="env.task")
    path = task_demonstrations("wide")
    assert path == tmp_path / "demos" / "wide.npz" and len(load_demonstrations(path)) == 5
    stamp = path.stat().st_mtime_ns
    assert task_demonstrations("wide", record=False) == path and path.stat().st_mtime_ns == stamp
