"""The training loop of residual SAC on the ProMP nominal (paper Sec. IV-A), CleanRL-readable.

``train(cfg, run_dir)`` reads top to bottom: build (demonstrations -> ProMP -> residual env, agent,
replay buffer, collector), then loop: collect a batch, extend the buffer, update (one SAC update per
collected frame once 100 frames are in the buffer), log, evaluate, checkpoint. ``adaptation.learn=false``
(the nominal) skips learning and runs the same evaluation, the paper's red dashed line.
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
from tqdm.auto import tqdm

from .agent import SACAgent
from .checkpoint import (
    CHECKPOINT_NAME,
    env_rng_state,
    load_checkpoint,
    rng_state,
    save_checkpoint,
    set_env_rng_state,
    set_rng_state,
)
from .config import validate_config
from .envs import fit_nominal, make_training_env, reward_potential
from .evaluation import evaluate, zero_residual_policy
from .exploration import CorrelatedExploration, HeldResidual
from .logging import MetricsHistory, make_logger, plot_learning_curves, plot_promp, write_summary, write_video
from .replay import (
    action_penalty,
    decision_transitions,
    make_replay_buffer,
    potential_shaping,
    prepare_for_replay,
)

__all__ = ["train", "build_agent", "EVAL_KEYS"]

log = _pylogging.getLogger("torchrl_residual.training")
EVAL_KEYS = ("eval/success_rate", "eval/steps_to_success", "eval/return")
_AGENT_KEYS = (
    "hidden",
    "actor_hidden",
    "gamma",
    "tau",
    "alpha_init",
    "lr_actor",
    "lr_critic",
    "lr_alpha",
    "loss_function",
    "init_scale",
    "scale_lb",
    "init_weight",
    "target_entropy",
    "critic_layer_norm",
    "actor_ema",
    "critic",
    "actor_eps",
    "ensemble",
    "num_qvalue_nets",
    "sub_sample_len",
)


def build_agent(cfg: dict, env) -> SACAgent:
    """The SAC agent of the validated config ``cfg`` for the training env ``env`` (its specs)."""
    extra = None
    if cfg["agent"]["privileged_critic"]:
        extra = ("privileged_state", env.observation_spec["privileged_state"].shape[-1])
    return SACAgent.build(
        env.observation_spec["observation"],
        env.full_action_spec_unbatched["action"],
        critic_extra=extra,
        **{k: cfg["agent"][k] for k in _AGENT_KEYS},
    )


def _seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def _log(logger, metrics: dict[str, float], step: int) -> None:
    if logger is None:
        return
    for key, value in metrics.items():
        logger.log_scalar(key, float(value), step=step)


def _record_video(cfg: dict, nominal, policy, path: Path) -> Path | None:
    """MP4 of the deterministic policy on the first eval start (Ubongo only: the toy has no camera)."""
    if not cfg["eval"]["video"] or not cfg["env"].get("video"):
        return None
    env = make_training_env(cfg, nominal, seed=cfg["eval"]["seed"], video=True)
    base = env.base_env
    frames: list[np.ndarray] = []

    def grab(e, td):
        frames.append(base.render().cpu().numpy())

    try:
        evaluate(env, policy, 1, cfg["eval"]["seed"], on_step=grab)
        return write_video(frames, path)
    finally:
        env.close(raise_if_closed=False)


def _first_start(cfg: dict, eval_env) -> torch.Tensor:
    """The interest object's position at the first eval start ``[3]`` (for the ProMP figure)."""
    eval_env.set_seed(cfg["eval"]["seed"])
    return eval_env.reset()["interest_pose"][..., :3].reshape(-1)


def _finish(
    cfg,
    run_dir: Path,
    history: MetricsHistory,
    final: dict,
    frames: int,
    updates: int,
    t_start: float,
    nominal,
    policy,
    eval_env,
    extra: dict | None = None,
) -> dict:
    start = _first_start(cfg, eval_env)
    title = f"{cfg['adaptation']['name']}, seed {cfg['seed']}"
    plot_learning_curves(history, run_dir / "learning_curves.png", title=title)
    try:
        plot_promp(nominal, start, cfg["residual"]["cond_std"], run_dir / "promp.png")
    except Exception as err:  # a figure must not lose a run's results
        log.warning("ProMP figure skipped: %s", err)
    try:
        video = _record_video(cfg, nominal, policy, run_dir / "final_policy.mp4")
    except Exception as err:  # rendering is optional; a run's results must not be lost to it
        log.warning("video skipped: %s", err)
        video = None
    summary = {
        **{k: final[k] for k in EVAL_KEYS},
        "eval/episodes": cfg["eval"]["episodes"],
        "best/success_rate": max(history.series("eval/success_rate")[1], default=final["eval/success_rate"]),
        "frames": frames,
        "updates": updates,
        "wall_clock_s": time.perf_counter() - t_start,
        "adaptation": cfg["adaptation"]["name"],
        "seed": cfg["seed"],
        "num_basis": nominal.num_basis,
        "basis_scores": nominal.basis_scores,
        "video": None if video is None else str(video.name),
        **(extra or {}),
        "config": cfg,
    }
    write_summary(run_dir / "summary.json", summary)
    return summary


def train(cfg: DictConfig | dict, run_dir: str | Path) -> dict[str, Any]:
    """Train (or, for the nominal, only evaluate) one run; every output goes to ``run_dir``.

    Returns:
        the summary written to ``summary.json``.
    """
    t_start = time.perf_counter()
    cfg = validate_config(cfg)
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(cfg["num_threads"])
    _seed_everything(cfg["seed"])
    total, ev, ck = cfg["total_frames"], cfg["eval"], cfg["checkpoint"]

    # ---- build: demonstrations -> ProMP -> residual envs (train + fixed-start eval)
    nominal = fit_nominal(cfg)
    env = make_training_env(cfg, nominal, seed=cfg["seed"])
    eval_env = make_training_env(cfg, nominal, seed=ev["seed"])
    history = MetricsHistory(run_dir / "metrics.csv")
    exp_name = f"{cfg['adaptation']['name']}_seed{cfg['seed']}"

    if not cfg["adaptation"]["learn"]:  # the nominal: same evaluation, no learning
        logger = make_logger(cfg, run_dir, exp_name)
        policy = zero_residual_policy(eval_env)
        final = evaluate(eval_env, policy, ev["episodes"], ev["seed"])
        for frames in sorted({0, total}):
            history.append({"frames": frames, **{k: final[k] for k in EVAL_KEYS}})
            _log(logger, {k: final[k] for k in EVAL_KEYS}, frames)
        env.close(raise_if_closed=False)
        summary = _finish(cfg, run_dir, history, final, total, 0, t_start, nominal, policy, eval_env)
        eval_env.close(raise_if_closed=False)
        return summary

    # ---- agent, replay buffer; resume if asked
    act_spec = env.full_action_spec_unbatched["action"]
    agent = build_agent(cfg, env)
    hold = cfg["residual"]["hold_steps"]
    eval_policy = HeldResidual(agent.eval_actor, hold)  # the deterministic actor, deciding every `hold` steps
    batch_size = cfg["agent"]["batch_size"]
    rb = make_replay_buffer(batch_size, cfg["agent"]["buffer_size"] or max(total, batch_size))
    frames = updates = episodes = 0
    next_eval, next_ckpt = 0, ck["every_frames"] or math.inf
    ckpt_path = run_dir / CHECKPOINT_NAME
    logger_id = None
    if cfg["resume"]:
        state = load_checkpoint(ckpt_path)
        agent.load_state_dict(state["agent"])
        if state.get("replay") is not None:
            rb.load_state_dict(state["replay"])
        set_rng_state(state["rng"])
        set_env_rng_state(env, state["env_rng"])
        frames, updates, episodes = state["frames"], state["updates"], state["episodes"]
        next_eval, next_ckpt = state["next_eval"], state["next_ckpt"]
        history = MetricsHistory(run_dir / "metrics.csv", state["history"])
        logger_id = state.get("logger_id")
        log.info("resumed from %s at %d frames", ckpt_path, frames)
    logger = make_logger(cfg, run_dir, exp_name, run_id=logger_id)
    if logger_id is None and logger is not None and hasattr(logger, "experiment"):
        logger_id = getattr(logger.experiment, "id", None)

    def evaluate_now() -> dict:
        metrics = evaluate(eval_env, eval_policy, ev["episodes"], ev["seed"])
        row = {
            "frames": frames,
            "updates": updates,
            "episodes": episodes,
            **{k: metrics[k] for k in EVAL_KEYS},
            **last_train,
        }
        history.append(row)
        _log(logger, {k: metrics[k] for k in EVAL_KEYS}, frames)
        return metrics

    def checkpoint_now() -> None:
        plot_learning_curves(history, run_dir / "learning_curves.png", title=exp_name)  # the curve so far
        save_checkpoint(
            ckpt_path,
            {
                "agent": agent.state_dict(),
                "replay": rb.state_dict() if ck["keep_replay"] else None,
                "rng": rng_state(),
                "env_rng": env_rng_state(env),
                "frames": frames,
                "updates": updates,
                "episodes": episodes,
                "next_eval": next_eval,
                "next_ckpt": next_ckpt,
                "history": history.rows,
                "logger_id": logger_id,
                "logger_step": frames,
            },
        )

    last_train: dict[str, float] = {}
    recent = collections.deque(maxlen=10)  # (episode reward, success) of the last episodes
    final = None
    if frames >= next_eval:
        final = evaluate_now()
        next_eval = frames + ev["every_frames"]
    fpb = cfg["collector"]["frames_per_batch"]
    remaining = total - frames
    pbar = tqdm(total=total, initial=frames, disable=not cfg["progress"], unit="frame", dynamic_ncols=True)

    # ---- loop: collect, extend, update, log, evaluate, checkpoint
    if remaining > 0:
        behaviour = agent.actor
        if cfg["agent"]["noise_correlation"] > 0 or cfg["agent"]["state_dependent_noise"]:
            behaviour = CorrelatedExploration(
                agent.actor,
                cfg["agent"]["noise_correlation"],
                state_dependent=cfg["agent"]["state_dependent_noise"],
            )
        behaviour = HeldResidual(behaviour, hold)
        collector = Collector(
            env,
            behaviour,
            frames_per_batch=min(fpb, remaining),
            total_frames=remaining,
            init_random_frames=max(0, cfg["collector"]["init_random_frames"] - frames),
            auto_register_policy_transforms=False,
        )
        shaping = reward_potential(cfg, env)
        for data in collector:
            n = data.numel()
            frames += n
            shaped = data if shaping is None else potential_shaping(data, shaping, cfg["agent"]["gamma"])
            shaped = action_penalty(shaped, cfg["agent"]["action_penalty"])
            stored = prepare_for_replay(
                decision_transitions(shaped, cfg["agent"]["gamma"], cfg["agent"]["n_steps"], hold),
                act_spec.shape[-1],
                cfg["agent"]["reward_scale"],
                cfg["agent"]["gated_only"],
            )
            if stored.shape[0]:
                rb.extend(stored)

            losses = None
            # one update per frame collected after the initial init_random_frames (utd_ratio per frame)
            eligible = frames - max(frames - n, cfg["collector"]["init_random_frames"])
            if eligible > 0 and len(rb) >= batch_size:
                for _ in range(max(1, round(eligible * cfg["collector"]["utd_ratio"]))):
                    losses = agent.update(rb.sample(), train_actor=frames >= cfg["agent"]["critic_burn_in"])
                    updates += 1
                collector.update_policy_weights_()

            done = data["next", "done"].squeeze(-1)  # [T]
            for r, s in zip(
                data["next", "episode_reward"][done].squeeze(-1).tolist(),
                data["next", "terminated"][done].squeeze(-1).tolist(),
            ):
                recent.append((r, float(s)))
                episodes += 1
            train_metrics = {"train/beta_mean": float(data["beta"].float().mean())}
            if done.any():
                train_metrics["train/episode_reward"] = float(data["next", "episode_reward"][done].mean())
                train_metrics["train/success"] = float(data["next", "terminated"][done].float().mean())
            if losses is not None:
                train_metrics.update({f"train/{k}": float(v) for k, v in losses.items() if v.ndim == 0})
            last_train = {k: v for k, v in {**last_train, **train_metrics}.items()}
            _log(logger, train_metrics, frames)

            if frames >= next_eval or frames >= total:
                final = evaluate_now()
                next_eval = frames + ev["every_frames"]
            if frames >= next_ckpt:
                next_ckpt = frames + ck["every_frames"]
                checkpoint_now()
            pbar.update(n)
            if recent:
                pbar.set_postfix(
                    reward=f"{np.mean([r for r, _ in recent]):.1f}",
                    success=f"{np.mean([s for _, s in recent]):.2f}",
                    eval=f"{history.rows[-1]['eval/success_rate']:.2f}",
                )
            if frames >= total:
                break
        collector.shutdown()
    pbar.close()
    if final is None or history.rows[-1]["frames"] != frames:
        final = evaluate_now()
    if ck["every_frames"]:
        checkpoint_now()
    summary = _finish(
        cfg,
        run_dir,
        history,
        final,
        frames,
        updates,
        t_start,
        nominal,
        eval_policy,
        eval_env,
        extra={"episodes": episodes, "alpha": last_train.get("train/alpha")},
    )
    if logger is not None and hasattr(logger, "experiment") and hasattr(logger.experiment, "finish"):
        logger.experiment.finish()
    eval_env.close(raise_if_closed=False)
    env.close(raise_if_closed=False)
    return summary
