"""The training loop of one residual learning run (paper Sec. IV-A), in the CleanRL / TorchRL sota layout.

``train(cfg, run_dir)`` reads top to bottom: build (demonstrations -> ProMP -> residual envs, learner,
collector), then loop: collect a batch, learn from it, log, evaluate, checkpoint. The learner is the
config's ``agent`` (:mod:`~torchrl_residual.training.learners`). ``adaptation.learn=false`` (the nominal)
skips learning and runs the same evaluation, the paper's red dashed line.
"""

from __future__ import annotations

import collections
import logging as _pylogging
import math
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig
from torchrl.collectors import Collector
from torchrl.record import PixelRenderTransform, VideoRecorder
from tqdm.auto import tqdm

from .background import make_evaluations
from .checkpoint import (
    CHECKPOINT_NAME,
    ResetRandomState,
    env_rng_state,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_env_rng_state,
    set_rng_state,
)
from .config import TrainConfig, to_dict
from .devices import on_device
from .envs import NominalModel, fit_nominal, make_training_env
from .evaluation import EVAL_KEYS, evaluate, new_start_metrics, zero_residual_policy
from .learners import make_learner
from .logging import (
    EpisodeTracker,
    MetricsHistory,
    RunMedia,
    make_logger,
    plot_learning_curves,
    plot_promp,
    write_summary,
)
from .resume import override_keys, resumed_config
from .validation import validate_config

__all__ = ["train"]

log = _pylogging.getLogger("torchrl_residual.training")


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def _log(logger, metrics: dict[str, float], step: int) -> None:
    if logger is not None:
        for key, value in metrics.items():
            logger.log_scalar(key, float(value), step=step)


#: What must be finite in a collected batch before a learner sees it.
_FINITE_KEYS = ("observation", "action", ("next", "observation"), ("next", "reward"))


def _refuse_non_finite(data, frames_before: int) -> None:
    """Raise ``ValueError`` naming the key and the frame of the first NaN or Inf in a batch ``[T]``."""
    for key in _FINITE_KEYS:
        value = data.get(key, None)
        if value is None or not value.is_floating_point():
            continue
        bad = ~torch.isfinite(value.reshape(value.shape[0], -1)).all(-1)  # [T]
        if bool(bad.any()):
            t = int(bad.nonzero()[0])
            name = key if isinstance(key, str) else "/".join(key)
            raise ValueError(
                f"collected batch: {name} is not finite at frame {frames_before + t + 1} (step {t} of the "
                f"batch): {value[t].tolist()}; refused before it reaches the learner and its replay"
            )


def _record_video(cfg: TrainConfig, nominal: NominalModel, policy, media: RunMedia, step: int) -> Path | None:
    """MP4 of the deterministic policy on the first eval start (Ubongo only: the toy has no camera), by
    TorchRL's ``PixelRenderTransform`` and ``VideoRecorder`` writing to the run's media logger."""
    if not cfg.eval.video or cfg.env.video is None:
        return None
    env = make_training_env(cfg, nominal, seed=cfg.eval.seed, video=True)
    env.append_transform(PixelRenderTransform(out_keys=["pixels"]))
    recorder = VideoRecorder(logger=media, tag="final_policy", in_keys=["pixels"], skip=1, make_grid=False)
    env.append_transform(recorder)
    try:
        evaluate(env, policy, 1, cfg.eval.seed)
        path = media.run_dir / "final_policy.mp4"
        recorder.dump(step=step)
        return path if path.exists() else None
    finally:
        env.close(raise_if_closed=False)


def _eval_batch(cfg: TrainConfig) -> int | None:
    """The eval env's batch (``eval.batch``, at most the episodes of one evaluation); ``None``: unbatched."""
    batch = min(cfg.eval.batch, cfg.eval.episodes)
    return batch if cfg.env.name == "ubongo" and batch > 1 else None


def _median_open_step(episodes: list[dict]) -> float | None:
    """The median over the final evaluation's episodes of the step at which the gate opened."""
    steps = [e["gate_open_step"] for e in episodes if e.get("gate_open_step") is not None]
    return float(np.median(steps)) if steps else None


#: The phases of a run whose wall seconds ``summary.json`` reports as ``time/<phase>_s``.
PHASES = ("build", "collect", "learn", "eval", "checkpoint", "figures", "video", "new_starts")


def _finish(cfg: TrainConfig, run_dir: Path, history: MetricsHistory, final: dict, nominal, policy, evals,
            extra: dict, media: RunMedia, seconds: collections.Counter) -> dict:  # fmt: skip
    """The run's new starts, figures, video and ``summary.json``; figures and video also go to the logger's
    run. ``seconds`` (wall seconds per phase so far) gets the finish's own phases. The new starts go to
    ``evals`` first, so that a background worker runs them while this process draws and renders."""
    step, ev = int(extra["frames"]), cfg.eval
    t = time.perf_counter()
    if ev.new_starts:
        evals.submit(policy, ev.new_starts, ev.new_seed, tag="new")
    seconds["new_starts"] += time.perf_counter() - t
    t = time.perf_counter()
    curves = plot_learning_curves(
        history, run_dir / "learning_curves.png", title=f"{cfg.adaptation.name}, seed {cfg.seed}"
    )
    media.log_image("learning_curves", curves, step)
    if nominal is not None:  # the ProMP (env=custom has its own nominal)
        start = final["episodes"][0]["start_interest_position"]  # the first eval start [3]
        try:
            media.log_image(
                "promp", plot_promp(nominal, start, cfg.residual.cond_std, run_dir / "promp.png"), step
            )
        except Exception as err:  # a figure must not lose a run's results
            log.warning("ProMP figure skipped: %s", err)
    seconds["figures"] += time.perf_counter() - t
    t = time.perf_counter()
    try:
        video = _record_video(cfg, nominal, policy, media, step)
    except Exception as err:  # rendering is optional; a run's results must not be lost to it
        log.warning("video skipped: %s", err)
        video = None
    seconds["video"] += time.perf_counter() - t
    t = time.perf_counter()
    new = new_start_metrics(evals.wait()[-1][1], ev.new_seed) if ev.new_starts else {}
    seconds["new_starts"] += time.perf_counter() - t
    summary = {
        **{k: final[k] for k in EVAL_KEYS},
        "eval/episodes": cfg.eval.episodes,
        **new,
        "best/success_rate": max(history.series("eval/success_rate")[1], default=final["eval/success_rate"]),
        "eval/gate_open_step": _median_open_step(final.get("episodes", [])),
        **extra,
        "adaptation": cfg.adaptation.name,
        "agent": cfg.agent.name,
        "seed": cfg.seed,
        "num_basis": None if nominal is None else nominal.num_basis,
        "basis_scores": None if nominal is None else nominal.basis_scores,
        "video": None if video is None else video.name,
        **{f"time/{phase}_s": seconds[phase] for phase in PHASES},
        "time/eval_background_s": evals.worker_seconds,  # the evaluation worker's own (0: in this process)
        "config": to_dict(cfg),
    }
    write_summary(run_dir / "summary.json", summary)
    return summary


def train(
    cfg: DictConfig | dict | TrainConfig, run_dir: str | Path, overrides: list[str] | None = None
) -> dict[str, Any]:
    """Train (or, for the nominal, only evaluate) one run; every output goes to ``run_dir``.

    With ``resume=true`` the run continues from ``<run_dir>/checkpoint.pt`` with the config stored there:
    ``cfg`` may change only the safe keys (:func:`~torchrl_residual.training.resume.resumed_config`).

    Args:
        cfg: the run's config (a composed Hydra config, a plain mapping or a :class:`TrainConfig`).
        run_dir: where every output goes.
        overrides: the command line's overrides (``train.py``); on resume only the keys they set are
            compared with the run's config. ``None`` compares every key.

    Returns:
        the summary written to ``summary.json``.
    """
    t_start = time.perf_counter()
    seconds: collections.Counter = collections.Counter()  # wall seconds per phase (PHASES)
    cfg = validate_config(cfg)
    run_dir = Path(run_dir)
    state = None
    if cfg.resume:  # the run's own config, before anything is built or written
        state = load_checkpoint(run_dir / CHECKPOINT_NAME)
        stored = state.get("config")
        if stored is not None:
            changed = None if overrides is None else override_keys(overrides)
            cfg = validate_config(resumed_config(stored, to_dict(cfg), changed))
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg.num_threads)
    _seed_everything(cfg.seed)
    total, ev, ck = cfg.total_frames, cfg.eval, cfg.checkpoint

    # ---- build: demonstrations -> ProMP -> residual envs (train + fixed-start eval)
    nominal = fit_nominal(cfg)
    env = make_training_env(cfg, nominal, seed=cfg.seed)
    reset_state = ResetRandomState()  # the env's random state before its last reset, for checkpoints
    env.append_transform(reset_state)
    history = MetricsHistory(run_dir / "metrics.csv")
    episode_log = MetricsHistory(run_dir / "episodes.csv")
    exp_name = f"{cfg.adaptation.name}_seed{cfg.seed}"
    seconds["build"] = time.perf_counter() - t_start

    if not cfg.adaptation.learn:  # the nominal: the same evaluation, no learning
        logger = make_logger(cfg, run_dir, exp_name)
        evals = make_evaluations(cfg, nominal, None, batch=_eval_batch(cfg))  # in this process
        policy = zero_residual_policy(evals.env)
        evals.submit(policy, ev.episodes, ev.seed)
        final = evals.wait()[0][1]
        history.append({"frames": 0, "episodes": 0, **{k: final[k] for k in EVAL_KEYS}})
        _log(logger, {k: final[k] for k in EVAL_KEYS}, 0)
        env.close(raise_if_closed=False)
        extra = {"frames": 0, "episodes": 0, "wall_clock_s": time.perf_counter() - t_start}
        seconds["eval"] = extra["wall_clock_s"] - seconds["build"]
        summary = _finish(
            cfg, run_dir, history, final, nominal, policy, evals, extra, RunMedia(run_dir, logger), seconds
        )
        evals.close()
        return summary

    # ---- learner; resume if asked
    t_build = time.perf_counter()
    learner = make_learner(cfg, env)
    # the envs step on the CPU; the learner's policies act from cfg.device (one transfer, OnDevice)
    behaviour, deterministic = (
        on_device(learner.policy, cfg.device),
        on_device(learner.eval_policy, cfg.device),
    )
    frames = episodes = 0
    next_eval, next_ckpt = 0, ck.every_frames or math.inf
    ckpt_path = run_dir / CHECKPOINT_NAME
    logger_id = None
    if state is not None:
        learner.load_state_dict(state["learner"])
        set_env_rng_state(env, state["env_rng"])  # the collector's first reset draws the run's next start
        frames, episodes = state["frames"], state["episodes"]
        next_eval, next_ckpt = state["next_eval"], state["next_ckpt"]
        history = MetricsHistory(run_dir / "metrics.csv", state["history"])
        episode_log = MetricsHistory(run_dir / "episodes.csv", state["episode_rows"])
        logger_id = state.get("logger_id")
        log.info("resumed from %s at %d frames (overrides: %s)", ckpt_path, frames, overrides)
    logger = make_logger(cfg, run_dir, exp_name, run_id=logger_id)
    if logger_id is None and logger is not None and hasattr(logger, "experiment"):
        logger_id = getattr(logger.experiment, "id", None)
    # the fixed-start evaluations: in this process, or in a worker beside it (training.background)
    evals = make_evaluations(cfg, nominal, deterministic, batch=_eval_batch(cfg))
    seconds["build"] += time.perf_counter() - t_build
    last_train: dict[str, float] = {}
    deferred: list[tuple[dict, int]] = []  # the training's logs after an evaluation whose result is pending
    final, last_eval = None, None  # the last evaluation's result and the frames it was submitted at

    def evaluate_now() -> None:
        nonlocal last_eval
        t_eval = time.perf_counter()
        evals.submit(deterministic, ev.episodes, ev.seed, tag=(frames, episodes, dict(last_train)))
        last_eval = frames
        seconds["eval"] += time.perf_counter() - t_eval

    def record_evaluations(block: bool = False) -> None:
        """The finished evaluations into metrics.csv and the logger, in order, then the logs they held."""
        nonlocal final
        t_eval = time.perf_counter()
        for (at, episodes_at, train_at), metrics in evals.wait() if block else evals.ready():
            history.append({"frames": at, "episodes": episodes_at, **{k: metrics[k] for k in EVAL_KEYS},
                            **train_at})  # fmt: skip
            _log(logger, {k: metrics[k] for k in EVAL_KEYS}, at)
            final = metrics
        seconds["eval"] += time.perf_counter() - t_eval
        if not evals.pending:
            for metrics, step in deferred:
                _log(logger, metrics, step)
            deferred.clear()

    def log_training(metrics: dict, step: int) -> None:  # after the pending evaluations' (steps only grow)
        if evals.pending:
            deferred.append((metrics, step))
        else:
            _log(logger, metrics, step)

    def checkpoint_now() -> None:
        record_evaluations(block=True)  # the history a resumed run continues
        t_ckpt = time.perf_counter()
        state = {
            "learner": learner.state_dict(keep_replay=ck.keep_replay),
            "rng": rng_state(),
            "env_rng": reset_state.state if reset_state.state is not None else env_rng_state(env),
            "frames": frames,
            "episodes": episodes,
            "next_eval": next_eval,
            "next_ckpt": next_ckpt,
            "history": history.rows,
            "episode_rows": episode_log.rows,
            "logger_id": logger_id,
            "config": to_dict(cfg),
        }
        save_checkpoint(ckpt_path, state)
        seconds["checkpoint"] += time.perf_counter() - t_ckpt

    if frames >= next_eval:
        evaluate_now()
        next_eval = frames + ev.every_frames
    remaining = total - frames
    tracker = EpisodeTracker(episode_log)
    pbar = tqdm(total=total, initial=frames, disable=not cfg.progress, unit="frame", dynamic_ncols=True)

    # ---- loop: collect, learn, log, evaluate, checkpoint
    if remaining > 0:
        t_collect = time.perf_counter()
        collector = Collector(
            env,
            behaviour,
            frames_per_batch=min(cfg.collector.frames_per_batch, remaining),
            total_frames=remaining,
            init_random_frames=max(0, learner.init_random_frames - frames),
            auto_register_policy_transforms=False,
        )
        if state is not None:  # after the collector's set-up, which calls the policy once (its noise draws)
            set_rng_state(state["rng"])
        for data in collector:
            t_learn = time.perf_counter()
            seconds["collect"] += t_learn - t_collect  # the collector's set-up and this batch
            _refuse_non_finite(data, frames)
            finished = tracker.add(data, frames)
            frames += data.numel()
            train_metrics = {f"train/{k}": v for k, v in learner.learn(data, frames).items()}
            collector.update_policy_weights_()
            seconds["learn"] += time.perf_counter() - t_learn

            episodes += len(finished)
            train_metrics["train/beta_mean"] = float(data["beta"].float().mean())
            if finished:
                train_metrics["train/episode_reward"] = float(np.mean([r["return"] for r in finished]))
                train_metrics["train/success"] = float(np.mean([r["success"] for r in finished]))
                train_metrics["train/unstable_episodes"] = sum(r["unstable"] for r in episode_log.rows)
            last_train.update(train_metrics)
            record_evaluations()
            log_training(train_metrics, frames)

            if frames >= next_eval or frames >= total:
                evaluate_now()
                next_eval = frames + ev.every_frames
            if frames >= next_ckpt:
                next_ckpt = frames + ck.every_frames
                checkpoint_now()
            pbar.update(data.numel())
            if episode_log.rows:
                recent = episode_log.rows[-10:]
                pbar.set_postfix(
                    reward=f"{np.mean([r['return'] for r in recent]):.1f}",
                    success=f"{tracker.success_rate(10):.2f}",
                    eval=f"{history.rows[-1]['eval/success_rate']:.2f}" if history.rows else "-",
                )
            t_collect = time.perf_counter()
            if frames >= total:
                break
        collector.shutdown()
    pbar.close()
    if last_eval != frames:
        evaluate_now()
    record_evaluations(block=True)
    if ck.every_frames:
        checkpoint_now()
    extra = {
        "frames": frames,
        "episodes": episodes,
        "train/success_last20": tracker.success_rate(20),
        "unstable_episodes": int(sum(r["unstable"] for r in episode_log.rows)),
        "wall_clock_s": time.perf_counter() - t_start,
        "eval_wall_clock_s": seconds["eval"],
    }
    extra.update(
        {k.removeprefix("train/"): v for k, v in last_train.items() if k in ("train/alpha", "train/updates")}
    )
    # the learner's last estimates: the response per axis and the lead, the grasp offset
    estimates = ("train/response_", "train/lead", "train/offset_")
    extra.update({k: v for k, v in last_train.items() if k.startswith(estimates)})
    media = RunMedia(run_dir, logger)
    summary = _finish(cfg, run_dir, history, final, nominal, deterministic, evals, extra, media, seconds)
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "finish"):
        logger.experiment.finish()
    evals.close()
    env.close(raise_if_closed=False)
    return summary
