"""The study report on a fake study of tiny toy runs: figures, the table's means, and bad study dirs."""

from __future__ import annotations

import json
import shutil
import statistics
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from torchrl_residual.report import load_runs, main, write_report
from torchrl_residual.study import main as study_main
from torchrl_residual.study import run_dir
from torchrl_residual.training import train

ROOT = Path(__file__).resolve().parents[1]
TOY = ["env=toy", "logger=none", "progress=false", "residual.nominal_steps=15", "eval.episodes=2",
       "eval.every_frames=50", "checkpoint.every_frames=0", "total_frames=100",
       "agent=sac", "agent.init_random_frames=20", "agent.updates_per_frame=0.25"]  # fmt: skip


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("study")
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        for strategy in ("nominal", "always", "delayed"):
            for seed in (0, 1):
                gate = ["adaptation.gate.start_step=5"] if strategy == "delayed" else []
                cfg = compose("config", overrides=[*TOY, f"adaptation={strategy}", f"seed={seed}", *gate])
                train(cfg, run_dir(out, "sac", strategy, seed))
    return out


def test_the_report_writes_the_figures_and_the_tables_means(study, tmp_path):
    tables = write_report(study, tmp_path)
    for name in ("fig7_sac.png", "eval_sac.png", "fig7_best.png", "results.md"):
        assert (tmp_path / name).stat().st_size > 1000 or name == "results.md", name
    rows = {r["strategy"]: r for r in tables["sac"]}
    assert set(rows) == {"nominal", "always", "delayed"}
    for strategy in ("always", "delayed"):
        summaries = [
            json.loads((run_dir(study, "sac", strategy, s) / "summary.json").read_text()) for s in (0, 1)
        ]
        final = [s["eval/success_rate"] for s in summaries]
        assert rows[strategy]["final"][0] == pytest.approx(statistics.fmean(final))
        assert rows[strategy]["final"][1] == pytest.approx(statistics.stdev(final))
        ret = [s["eval/return"] for s in summaries]
        assert rows[strategy]["return"][0] == pytest.approx(statistics.fmean(ret))
        # the training-episode success over the last 20 episodes, from the rows of episodes.csv
        last20 = []
        for seed in (0, 1):
            lines = (run_dir(study, "sac", strategy, seed) / "episodes.csv").read_text().splitlines()[1:]
            header = (
                (run_dir(study, "sac", strategy, seed) / "episodes.csv")
                .read_text()
                .splitlines()[0]
                .split(",")
            )
            success = [float(line.split(",")[header.index("success")]) for line in lines][-20:]
            last20.append(sum(success) / len(success))
        assert rows[strategy]["train_last20"][0] == pytest.approx(statistics.fmean(last20))
    assert rows["nominal"]["train_last20"] is None and rows["nominal"]["seeds"] == 2
    assert not (tmp_path / "strip_sac.png").exists()  # the toy has no camera: no videos, no strips
    assert (tmp_path / "promp.png").stat().st_size > 1000  # the ProMP figure of a run
    text = (tmp_path / "results.md").read_text()
    assert "| always | 2 |" in text and "![sac](fig7_sac.png)" in text
    assert not (tmp_path / "cover.png").exists()  # no run of the variance gate: no cover


def test_the_per_run_rows_read_each_runs_episodes(study, tmp_path):
    import csv

    from torchrl_residual.report import seed_rows

    runs = load_runs(study)["sac"]
    rows = seed_rows(runs["always"])
    assert [r["seed"] for r in rows] == [0, 1]
    for row in rows:
        path = run_dir(study, "sac", "always", row["seed"])
        with open(path / "episodes.csv") as f:
            episodes = list(csv.DictReader(f))
        success = [float(e["success"]) for e in episodes]
        rewards = [float(e["return"]) for e in episodes]
        summary = json.loads((path / "summary.json").read_text())
        assert row["final"] == summary["eval/success_rate"] and row["best"] == summary["best/success_rate"]
        assert row["train_success_last20"] == pytest.approx(summary["train/success_last20"])
        assert row["train_return_last20"] == pytest.approx(statistics.fmean(rewards[-20:]))
        assert row["success_first10"] == pytest.approx(statistics.fmean(success[:10]))
        assert row["episode0_success"] == success[0]
        first = [i for i, s in enumerate(success) if s > 0.5]
        assert row["first_success"] == (first[0] if first else None)
    (nominal,) = {r["episode0_success"] for r in seed_rows(runs["nominal"])}  # no training episodes
    assert nominal is None
    write_report(study, tmp_path)
    assert "| always | 1 |" in (tmp_path / "results.md").read_text()  # the per-run table


def test_the_snapshot_strips_come_from_the_runs_videos(study, tmp_path):
    import torch

    from torchrl_residual.training.logging import RunMedia

    copy = tmp_path / "study"
    shutil.copytree(study, copy)
    clip = torch.randint(0, 255, (1, 12, 3, 24, 32), dtype=torch.uint8)  # [1, T, C, H, W]
    for strategy in ("nominal", "always", "delayed"):  # the first seed of each strategy has a video
        RunMedia(run_dir(copy, "sac", strategy, 0)).log_video("final_policy", clip)
    write_report(copy, tmp_path / "out")
    assert (tmp_path / "out" / "strip_sac.png").stat().st_size > 1000
    assert "(strip_sac.png)" in (tmp_path / "out" / "results.md").read_text()


def test_the_cover_shows_the_scene_and_each_learners_eval_under_the_variance_gate(study, tmp_path):
    import torch

    from torchrl_residual.training.logging import RunMedia

    copy = tmp_path / "study"
    shutil.copytree(study, copy)
    for seed in (0, 1):  # the variance runs: a copy of the always-on runs with their adaptation renamed
        target = run_dir(copy, "sac", "variance", seed)
        shutil.copytree(run_dir(copy, "sac", "always", seed), target)
        summary = json.loads((target / "summary.json").read_text())
        (target / "summary.json").write_text(json.dumps({**summary, "adaptation": "variance"}))
    write_report(copy, tmp_path / "plain")
    plain = (tmp_path / "plain" / "cover.png").stat().st_size  # the curve alone: no videos
    clip = torch.randint(0, 255, (1, 12, 3, 24, 32), dtype=torch.uint8)  # [1, T, C, H, W]
    RunMedia(run_dir(copy, "sac", "variance", 0)).log_video("final_policy", clip)
    write_report(copy, tmp_path / "out")
    assert (tmp_path / "out" / "cover.png").stat().st_size > plain > 1000  # the scene's two frames added
    assert "](cover.png)" in (tmp_path / "out" / "results.md").read_text()


def test_an_ablation_plots_success_against_the_swept_value_with_the_gates_opening_step(tmp_path):
    from torchrl_residual.ablation import write_ablation
    from torchrl_residual.study import sweep_values

    key, values = sweep_values("adaptation.gate.start_step=2,5")
    assert (key, values) == ("adaptation.gate.start_step", ["2", "5"])
    study = tmp_path / "sweep"
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        for value in values:
            for seed in (0, 1):
                setting = f"{key}={value}"
                cfg = compose("config", overrides=[*TOY, "adaptation=delayed", setting, f"seed={seed}"])
                train(cfg, run_dir(study, "sac", "delayed", seed, setting))
    tables = write_ablation(study, key, tmp_path / "out")
    rows = tables["sac/delayed"]
    assert [r["value"] for r in rows] == [2, 5] and [r["seeds"] for r in rows] == [2, 2]
    assert [r["gate_open_step"] for r in rows] == [2, 5]  # the delayed gate opens at its start step
    for row, value in zip(rows, values):
        dirs = [run_dir(study, "sac", "delayed", s, f"{key}={value}") for s in (0, 1)]
        finals = [json.loads((d / "summary.json").read_text())["eval/success_rate"] for d in dirs]
        assert row["final"][0] == pytest.approx(statistics.fmean(finals))
    assert (tmp_path / "out" / f"ablation_{key}.png").stat().st_size > 1000
    assert "| sac | delayed | 5 | 2 |" in (tmp_path / "out" / f"ablation_{key}.md").read_text()
    with pytest.raises(ValueError, match=r"--ablation agent.nothing: .* has no such config key"):
        write_ablation(study, "agent.nothing", tmp_path / "out")


def test_bad_study_dirs_are_named(study, tmp_path, capsys):
    with pytest.raises(ValueError, match=r"no run directories .* below"):
        load_runs(tmp_path)
    broken = tmp_path / "broken"
    shutil.copytree(run_dir(study, "sac", "always", 0), broken / "sac" / "always" / "seed0")
    (broken / "sac" / "always" / "seed0" / "metrics.csv").unlink()
    with pytest.raises(ValueError, match=r"seed0 has a summary.json but no metrics.csv"):
        load_runs(broken)
    mixed = tmp_path / "mixed"
    for seed in (0, 1):
        shutil.copytree(run_dir(study, "sac", "always", seed), mixed / f"seed{seed}")
    summary = json.loads((mixed / "seed1" / "summary.json").read_text())
    summary["config"]["total_frames"] = 400
    (mixed / "seed1" / "summary.json").write_text(json.dumps(summary))
    with pytest.raises(
        ValueError, match=r"sac / always mixes budgets \(total_frames\): .*seed0 \(100\), .*seed1 \(400\)"
    ):
        load_runs(mixed)
    with pytest.raises(SystemExit):  # the CLI: argparse's usage line and the problem
        main([str(tmp_path / "empty-nothing")])
    assert "is not a directory" in capsys.readouterr().err


def test_the_study_command_skips_finished_runs_and_checks_its_arguments(study, capsys):
    paths = study_main(["--out", str(study), "--agents", "sac", "--strategies", "always", "--seeds", "0", "1",
                        "--frames", "100"])  # fmt: skip
    assert paths == [run_dir(study, "sac", "always", s) for s in (0, 1)]  # both finished: nothing ran
    assert not (paths[0] / "study_run.log").exists()
    with pytest.raises(SystemExit):
        study_main(["--out", str(study), "--frames", "300"])  # another budget into the same study
    assert "another budget" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        study_main(["--strategies", "sometimes"])
    assert "invalid choice: 'sometimes'" in capsys.readouterr().err


def test_the_study_command_runs_a_sweep_through_train_py(tmp_path):
    """Each value of ``--sweep`` is one train.py run in its ``<key>=<value>`` folder (a path Hydra's
    override grammar takes only quoted) with that value in its config."""
    overrides = [o for o in TOY if not o.startswith(("logger", "progress", "total_frames"))]
    out = tmp_path / "sweep"
    sweep = ["--sweep", "adaptation.gate.start_step=2,5"]
    paths = study_main(["--out", str(out), "--agents", "sac", "--strategies", "delayed", "--seeds", "0",
                        "--frames", "40", *sweep, *overrides])  # fmt: skip
    assert paths == [run_dir(out, "sac", "delayed", 0, f"adaptation.gate.start_step={v}") for v in (2, 5)]
    for path, value in zip(paths, (2, 5)):
        summary = json.loads((path / "summary.json").read_text())
        assert summary["config"]["adaptation"]["gate"]["start_step"] == value and summary["frames"] == 40


def test_a_rates_band_stays_within_zero_and_one():
    import matplotlib.pyplot as plt
    import numpy as np

    from torchrl_residual.report import _band

    curves = [np.array([1.0, 0.5]), np.array([1.0, 0.5]), np.array([0.0, 0.5])]  # [seeds][evaluations]
    for rate, inside in ((True, True), (False, False)):
        fig, ax = plt.subplots()
        _band(ax, curves, 0.0, 500.0, "runs", "tab:blue", rate=rate)
        y = ax.collections[0].get_paths()[0].vertices[:, 1]
        assert ((y >= 0) & (y <= 1)).all() == inside  # 0.67 +- 0.47 at the first evaluation
        plt.close(fig)


def test_a_study_through_a_hydra_launcher_skips_finished_runs_and_reports(tmp_path):
    """``--launcher submitit_local``: the runs that have not finished go to one train.py multirun per learner
    and strategy, into the study's layout; a finished run is not run again, and the report reads them all."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    overrides = [o for o in TOY if not o.startswith(("logger", "progress", "total_frames"))]
    out = tmp_path / "study"
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):  # seed 0 has finished
        cfg = compose("config", overrides=[*overrides, "logger=none", "progress=false", "total_frames=40",
                                           "agent=sac", "adaptation=always", "seed=0"])  # fmt: skip
    train(cfg, run_dir(out, "sac", "always", 0))
    done = (run_dir(out, "sac", "always", 0) / "summary.json").stat().st_mtime_ns
    paths = study_main(["--out", str(out), "--agents", "sac", "--strategies", "always", "--frames", "40",
                        "--seeds", "0", "1", "--launcher", "submitit_local", *overrides])  # fmt: skip
    assert paths == [run_dir(out, "sac", "always", s) for s in (0, 1)]
    assert (paths[0] / "summary.json").stat().st_mtime_ns == done  # finished: not run again
    assert list(paths[0].parent.glob("study_multirun_*.log")) == [paths[0].parent / "study_multirun_1.log"]
    summary = json.loads((paths[1] / "summary.json").read_text())
    assert summary["frames"] == 40 and summary["seed"] == 1 and summary["config"]["env"]["name"] == "toy"
    tables = write_report(out, tmp_path / "report")
    assert [r["strategy"] for r in tables["sac"]] == ["always"] and tables["sac"][0]["seeds"] == 2


def _as_task(src: Path, dst: Path, task: str) -> None:
    """A copy of a finished run whose config names ``task`` (the toy env has no task family)."""
    shutil.copytree(src, dst)
    summary = json.loads((dst / "summary.json").read_text())
    summary["config"]["env"]["task"] = task
    (dst / "summary.json").write_text(json.dumps(summary))


def test_a_study_over_tasks_skips_finished_runs_and_reports_one_table_per_task(study, tmp_path, capsys):
    out = tmp_path / "tasks"
    for task in ("bar", "tight"):
        for seed in (0, 1):
            dst = run_dir(out, "sac", "always", seed, f"env.task={task}")
            _as_task(run_dir(study, "sac", "always", seed), dst, task)
    paths = study_main(["--out", str(out), "--agents", "sac", "--strategies", "always", "--seeds", "0", "1",
                        "--frames", "100", "--tasks", "bar", "tight"])  # fmt: skip
    expected = [run_dir(out, "sac", "always", s, f"env.task={t}") for t in ("bar", "tight") for s in (0, 1)]
    assert paths == expected
    assert not any((p / "study_run.log").exists() for p in paths)  # all finished: nothing ran
    tables = write_report(out, tmp_path / "report")
    assert sorted(tables) == ["bar/sac", "tight/sac"]
    text = (tmp_path / "report" / "results.md").read_text()
    assert "## Task `bar`" in text and "## Task `tight`" in text
    assert (tmp_path / "report" / "fig7_sac_bar.png").exists()
    for bad, message in ((["--tasks", "nope"], "unknown task(s) ['nope']"),
                         (["--tasks", "bar", "--sweep", "seed=1,2"], "give one of them")):  # fmt: skip
        with pytest.raises(SystemExit):
            study_main(["--out", str(tmp_path / "other"), *bad])
        assert message in capsys.readouterr().err
