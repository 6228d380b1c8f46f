"""The final-policy video and the figures: files in the run dir, and media in the W&B run."""

from __future__ import annotations

from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import torch
from hydra import compose, initialize_config_dir

from torchrl_residual.training import train
from torchrl_residual.training.logging import RunMedia

ROOT = Path(__file__).resolve().parents[1]


def test_run_media_writes_the_recorders_clip_as_an_mp4(tmp_path):
    clip = torch.zeros(1, 4, 3, 24, 32, dtype=torch.uint8)  # [1, T, C, H, W], VideoRecorder's layout
    clip[0, :, 0] = torch.arange(4, dtype=torch.uint8).mul(60).view(4, 1, 1)  # red ramps up over time
    path = RunMedia(tmp_path, logger=None).log_video("clip", clip)
    frames = np.stack(imageio.mimread(path, memtest=False))
    assert frames.shape == (4, 24, 32, 3) and imageio.get_reader(path).get_meta_data()["fps"] == 10
    assert np.allclose(frames[:, 12, 16, 0], [0, 60, 120, 180], atol=12)  # H.264 is lossy


def test_the_final_policy_video_and_figures_reach_the_run_dir_and_the_wandb_run(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_SILENT", "true")
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose(
            "config",
            overrides=[
                "logger=wandb",
                "logger.mode=offline",
                "progress=false",
                "total_frames=100",
                "eval.episodes=1",
                "eval.every_frames=100",
                "checkpoint.every_frames=0",
                "eval.new_starts=0",
                "eval.background=false",  # the media are checked here, the worker in test_background.py
                "agent=directional",
                "agent.updates_per_episode=20",  # the media are checked, not the learning
                "env.video.height=48",
                "env.video.width=64",
            ],  # fmt: skip
        )
    summary = train(cfg, tmp_path)
    assert summary["video"] == "final_policy.mp4"
    frames = np.stack(imageio.mimread(tmp_path / "final_policy.mp4", memtest=False))
    assert frames.shape == (101, 48, 64, 3)  # the reset frame and 100 steps, by PixelRenderTransform
    assert frames.std() > 1.0  # a rendered scene, not a blank
    media = next((tmp_path / "wandb").glob("offline-run-*")) / "files" / "media"
    assert len(list((media / "videos").glob("final_policy_*.mp4"))) == 1
    for figure in ("promp", "learning_curves"):  # logged as images, and kept as files
        assert (
            len(list((media / "images").glob(f"{figure}_*.png"))) == 1
            and (tmp_path / f"{figure}.png").exists()
        )
