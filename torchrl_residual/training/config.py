"""Validation of the training configuration (``conf/config.yaml``), in one place, at start-up.

:func:`validate_config` checks every key the training reads and raises ``ValueError`` naming the key
(``agent.lr_actor: expected a number > 0, got -1.0``), so a bad override fails before any env is built.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from omegaconf import DictConfig, OmegaConf

__all__ = ["validate_config", "ENV_NAMES", "LOGGER_BACKENDS"]

ENV_NAMES = ("ubongo", "toy")
LOGGER_BACKENDS = ("wandb", "csv", "none")
WANDB_MODES = ("offline", "online", "disabled")


def _get(cfg: Mapping, key: str) -> Any:
    node: Any = cfg
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            raise ValueError(f"{key}: missing from the config")
        node = node[part]
    return node


def _int(cfg, key, low: int | None = None) -> int:
    v = _get(cfg, key)
    if isinstance(v, bool) or not isinstance(v, int):
        raise ValueError(f"{key}: expected an integer, got {v!r}")
    if low is not None and v < low:
        raise ValueError(f"{key}: expected an integer >= {low}, got {v}")
    return v


def _num(
    cfg,
    key,
    low: float | None = None,
    high: float | None = None,
    strict_low: bool = False,
    strict_high: bool = False,
) -> float:
    v = _get(cfg, key)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ValueError(f"{key}: expected a finite number, got {v!r}")
    if low is not None and (v <= low if strict_low else v < low):
        raise ValueError(f"{key}: expected a number {'>' if strict_low else '>='} {low}, got {v}")
    if high is not None and (v >= high if strict_high else v > high):
        raise ValueError(f"{key}: expected a number {'<' if strict_high else '<='} {high}, got {v}")
    return float(v)


def _bool(cfg, key) -> bool:
    v = _get(cfg, key)
    if not isinstance(v, bool):
        raise ValueError(f"{key}: expected true or false, got {v!r}")
    return v


def _choice(cfg, key, choices) -> str:
    v = _get(cfg, key)
    if v not in choices:
        raise ValueError(f"{key}: expected one of {list(choices)}, got {v!r}")
    return v


def validate_config(cfg: DictConfig | Mapping) -> dict:
    """Check the training config; return it resolved as a plain dict.

    Raises:
        ValueError: naming the first invalid key and what is wrong with it.
    """
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    if not isinstance(cfg, Mapping):
        raise ValueError(f"config: expected a mapping, got {type(cfg).__name__}")
    cfg = dict(cfg)
    _int(cfg, "seed", 0)
    _int(cfg, "total_frames", 0)
    _bool(cfg, "resume")
    _bool(cfg, "progress")
    _int(cfg, "num_threads", 1)
    _get(cfg, "device")
    demos = _get(cfg, "demos")
    if demos is not None and not isinstance(demos, str):
        raise ValueError(f"demos: expected null or a path, got {demos!r}")

    nb = _get(cfg, "promp.num_basis")
    if nb != "auto":
        if isinstance(nb, bool) or not isinstance(nb, int) or nb < 2:
            raise ValueError(f"promp.num_basis: expected an integer >= 2 or 'auto', got {nb!r}")
    cands = _get(cfg, "promp.num_basis_candidates")
    if (
        not isinstance(cands, list)
        or not cands
        or any(isinstance(c, bool) or not isinstance(c, int) or c < 2 for c in cands)
    ):
        raise ValueError(
            f"promp.num_basis_candidates: expected a non-empty list of integers >= 2, got {cands!r}"
        )

    _num(cfg, "residual.max_delta_pos", 0.0, strict_low=True)
    _num(cfg, "residual.max_delta_rot", 0.0, math.pi, strict_low=True)
    _int(cfg, "residual.nominal_steps", 1)
    _num(cfg, "residual.cond_std", 0.0, strict_low=True)
    _bool(cfg, "residual.include_phase")
    _int(cfg, "residual.hold_steps", 1)
    _bool(cfg, "residual.pose_delta")
    _num(cfg, "residual.delta_scale", 0.0, strict_low=True)
    if _get(cfg, "residual.rate") is not None:
        _num(cfg, "residual.rate", 0.0, 2.0, strict_low=True)
    extra = _get(cfg, "residual.extra_obs_poses")
    allowed = ("nominal_pose", "env_action")
    if (
        not isinstance(extra, (list, tuple))
        or any(k not in allowed for k in extra)
        or len(set(extra)) < len(extra)
    ):
        raise ValueError(
            f"residual.extra_obs_poses: expected distinct keys from {list(allowed)}, got {extra!r}"
        )
    pos_scale = _get(cfg, "residual.obs_position_scale")
    if isinstance(pos_scale, (list, tuple)):  # per axis (x, y, z of T)
        if len(pos_scale) != 3 or any(
            isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 for v in pos_scale
        ):
            raise ValueError(
                f"residual.obs_position_scale: expected a positive number or 3 of them, got {pos_scale!r}"
            )
    else:
        _num(cfg, "residual.obs_position_scale", 0.0, strict_low=True)
    _num(cfg, "residual.obs_orientation_scale", 0.0, strict_low=True)

    _int(cfg, "collector.frames_per_batch", 1)
    _int(cfg, "collector.init_random_frames", 0)
    _num(cfg, "collector.utd_ratio", 0.0, strict_low=True)

    _int(cfg, "eval.every_frames", 1)
    _int(cfg, "eval.episodes", 1)
    _int(cfg, "eval.seed", 0)
    _bool(cfg, "eval.video")
    _int(cfg, "checkpoint.every_frames", 0)
    _bool(cfg, "checkpoint.keep_replay")

    name = _get(cfg, "adaptation.name")
    if not isinstance(name, str) or not name:
        raise ValueError(f"adaptation.name: expected a name, got {name!r}")
    _bool(cfg, "adaptation.learn")
    gate = _get(cfg, "adaptation.gate")
    if not isinstance(gate, Mapping) or not isinstance(gate.get("_target_"), str):
        raise ValueError(f"adaptation.gate: expected a mapping with a _target_ class path, got {gate!r}")

    _choice(cfg, "env.name", ENV_NAMES)
    env_cfg = _get(cfg, "env.config")
    if env_cfg is not None and not isinstance(env_cfg, Mapping):
        raise ValueError(f"env.config: expected a mapping, got {env_cfg!r}")
    video = _get(cfg, "env.video")
    if video is not None:
        _int(cfg, "env.video.height", 16)
        _int(cfg, "env.video.width", 16)

    agent = _get(cfg, "agent")
    agent = agent if isinstance(agent, Mapping) else {}

    def widths(value) -> bool:  # a list of positive layer widths
        return isinstance(value, list) and all(
            isinstance(h, int) and not isinstance(h, bool) and h >= 1 for h in value
        )

    hidden = agent.get("hidden")
    if not (widths(hidden) and hidden):
        raise ValueError(f"agent.hidden: expected a non-empty list of positive integers, got {hidden!r}")
    actor_hidden = agent.get("actor_hidden")
    if actor_hidden is not None and not widths(actor_hidden):
        raise ValueError(
            f"agent.actor_hidden: expected null or a list of positive integers ([] = linear), "
            f"got {actor_hidden!r}"
        )
    _num(cfg, "agent.gamma", 0.0, 1.0, strict_high=True)
    _num(cfg, "agent.tau", 0.0, 1.0, strict_low=True)
    _num(cfg, "agent.alpha_init", 0.0, strict_low=True)
    for key in ("lr_actor", "lr_critic", "lr_alpha"):
        _num(cfg, f"agent.{key}", 0.0, strict_low=True)
    _choice(cfg, "agent.loss_function", ("l2", "l1", "smooth_l1"))
    batch = _int(cfg, "agent.batch_size", 1)
    buffer = None if _get(cfg, "agent.buffer_size") is None else _int(cfg, "agent.buffer_size", 1)
    if buffer is not None and buffer < batch:
        raise ValueError(f"agent.buffer_size: must be >= agent.batch_size ({batch}), got {buffer}")
    scale_lb = _num(cfg, "agent.scale_lb", 0.0, strict_low=True)
    _num(cfg, "agent.init_scale", scale_lb, strict_low=True)
    _num(cfg, "agent.init_weight", 0.0)
    _num(cfg, "agent.reward_scale", 0.0, strict_low=True)
    _int(cfg, "agent.critic_burn_in", 0)
    _bool(cfg, "agent.critic_layer_norm")
    _choice(cfg, "agent.critic", ("mlp", "dueling"))
    _num(cfg, "agent.actor_eps", 0.0, strict_low=True)
    ensemble = _choice(cfg, "agent.ensemble", ("sac", "redq"))
    nets = _int(cfg, "agent.num_qvalue_nets", 2)
    if ensemble == "redq":
        sub = _int(cfg, "agent.sub_sample_len", 1)
        if sub >= nets:
            raise ValueError(f"agent.sub_sample_len: must be below agent.num_qvalue_nets ({nets}), got {sub}")
    if _bool(cfg, "agent.privileged_critic") and _get(cfg, "env.name") != "ubongo":
        raise ValueError("agent.privileged_critic: only the ubongo env has a privileged_state")
    if _num(cfg, "agent.potential_shaping", 0.0) > 0 and _get(cfg, "env.name") != "ubongo":
        raise ValueError("agent.potential_shaping: only the ubongo env has the paper's reward to shape")
    _num(cfg, "agent.action_penalty", 0.0)
    _bool(cfg, "agent.gated_only")
    _int(cfg, "agent.n_steps", 1)
    _num(cfg, "agent.actor_ema", 0.0, 1.0, strict_high=True)
    _num(cfg, "agent.noise_correlation", 0.0, 1.0, strict_high=True)
    _bool(cfg, "agent.state_dependent_noise")
    if _get(cfg, "agent.target_entropy") != "auto":
        _num(cfg, "agent.target_entropy")

    backend = _choice(cfg, "logger.backend", LOGGER_BACKENDS)
    if backend == "wandb":
        _choice(cfg, "logger.mode", WANDB_MODES)
        project = _get(cfg, "logger.project")
        if not isinstance(project, str) or not project:
            raise ValueError(f"logger.project: expected a project name, got {project!r}")
    return cfg
