"""Checking a training config: every range, the budget, the gate and env arguments, the device.

:func:`validate_config` turns a composed Hydra config (or a plain dict, e.g. a run's ``summary.json``) into a
:class:`~torchrl_residual.training.config.TrainConfig`, raising :class:`UsageError` (a ``ValueError``) that
names the key on the first bad value::

    agent.lr: expected > 0, got 0
    adaptation.gate.eps: expected > 0, got 0

Examples:
    >>> cfg = validate_config({"agent": {"name": "sac", "lr": 1e-3}})
    >>> cfg.agent.lr, cfg.agent.gamma, cfg.adaptation.name
    (0.001, 0.99, 'variance')
    >>> validate_config({"eval": {"episodes": 0}})
    Traceback (most recent call last):
    ...
    torchrl_residual.training.validation.UsageError: eval.episodes: expected >= 1, got 0
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from typing import Any

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import OmegaConfBaseException

from .config import AGENT_CONFIGS, DEFAULT_GATE, TrainConfig, to_dict

__all__ = ["UsageError", "validate_config"]


def _range_error(value: Any, bounds: tuple) -> str | None:
    gt, ge, lt, le = bounds
    if isinstance(value, float) and not math.isfinite(value):
        return f"expected a finite number, got {value}"
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return f"expected a number, got {value!r}"
    for limit, ok, op in ((gt, lambda v, x: v > x, ">"), (ge, lambda v, x: v >= x, ">="),
                          (lt, lambda v, x: v < x, "<"), (le, lambda v, x: v <= x, "<=")):  # fmt: skip
        if limit is not None and not ok(value, limit):
            return f"expected {op} {limit:g}, got {value:g}"
    return None


def _check(node: Any, path: str) -> None:
    """Raise ``ValueError("<path>.<field>: ...")`` on the first field of ``node`` (and below) out of range."""
    for f in dataclasses.fields(node):
        value, key = getattr(node, f.name), f"{path}{f.name}"
        message = None
        if "bounds" in f.metadata and value is not None:
            message = _range_error(value, f.metadata["bounds"])
        elif "choices" in f.metadata and value not in f.metadata["choices"]:
            message = f"expected one of {list(f.metadata['choices'])}, got {value!r}"
        elif f.metadata.get("widths") and (not value or min(value) < 1):
            message = f"expected a non-empty list of positive integers, got {value}"
        if message is not None:
            raise ValueError(f"{key}: {message}")
        if dataclasses.is_dataclass(value):
            _check(value, f"{key}.")
    for name, message in node.check() if hasattr(node, "check") else ():
        raise ValueError(f"{path}{name}: {message}")


def _check_budget(cfg: TrainConfig) -> None:
    """The replay buffer keeps every transition of a run: refuse a budget (or an extension) it cannot hold."""
    size = getattr(cfg.agent, "buffer_size", None)
    if size is not None and cfg.adaptation.learn and cfg.total_frames > size:
        raise ValueError(
            f"agent.buffer_size: the replay buffer holds {size} transitions, fewer than total_frames "
            f"({cfg.total_frames}); raise agent.buffer_size to at least {cfg.total_frames}"
        )


def _check_components(cfg: TrainConfig) -> None:
    """Build what the config names once (the gate, the env config), so that a bad argument fails now."""
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    try:
        instantiate(cfg.adaptation.gate)
    except InstantiationException as err:
        cause = err.__cause__ if err.__cause__ is not None else err
        prefix = "adaptation.gate." if isinstance(cause, ValueError) else "adaptation.gate: "
        raise ValueError(f"{prefix}{cause}") from err
    if cfg.env.name == "ubongo":
        from torchrl_residual.envs import UbongoEnvConfig

        try:
            UbongoEnvConfig.from_dict(cfg.env.config)
        except ValueError as err:
            raise ValueError(f"env.config: {err}") from err
    if cfg.env.name == "custom":
        _check_custom_env(cfg)


#: Learners whose targets need the Panda's poses and goal (ee_pose, interest_pose, nominal_pose).
POSE_LEARNERS = ("directional", "sac_directional")
#: Gates that read what only the ProMP nominal writes.
PROMP_GATES = {"VarianceGate": "std (nominal_std)"}


def _check_custom_env(cfg: TrainConfig) -> None:
    from hydra.utils import get_object

    if cfg.agent.name in POSE_LEARNERS:
        raise ValueError(
            f"agent.name: {cfg.agent.name!r} learns from the end-effector's and the interest object's pose "
            "error, which env=custom does not have; use agent=sac"
        )
    gate = str(cfg.adaptation.gate.get("_target_", "")).rsplit(".", 1)[-1]
    if gate in PROMP_GATES:
        raise ValueError(
            f"adaptation: {cfg.adaptation.name!r} ({gate}) reads the ProMP nominal's {PROMP_GATES[gate]}, "
            "which env=custom does not have; use adaptation=always, time, delayed or nominal (distance reads "
            "a pose key)"
        )
    for key in ("make", "nominal"):
        target = getattr(cfg.env, key)["_target_"]
        try:
            get_object(target)
        except Exception as err:  # ImportError, AttributeError, ValueError from Hydra's locate
            raise ValueError(f"env.{key}._target_: cannot import {target!r} ({err})") from None


class UsageError(ValueError):
    """A bad config value or run directory: ``train.py`` prints it as a message, without a traceback."""


def validate_config(cfg: DictConfig | Mapping | TrainConfig) -> TrainConfig:
    """The checked :class:`TrainConfig` of a composed Hydra config or a (partial) plain mapping.

    Missing keys take the dataclasses' defaults; the learner's dataclass is chosen by ``agent.name``.

    Raises:
        UsageError: (a ``ValueError``) naming the first invalid key and what is wrong with it.
    """
    try:
        return _validate(cfg)
    except UsageError:
        raise
    except ValueError as err:
        raise UsageError(str(err)) from err


def _validate(cfg: DictConfig | Mapping | TrainConfig) -> TrainConfig:
    if isinstance(cfg, TrainConfig):
        cfg = to_dict(cfg)
    if isinstance(cfg, DictConfig):
        cfg = OmegaConf.to_container(cfg, resolve=True)
    if not isinstance(cfg, Mapping):
        raise ValueError(f"config: expected a mapping, got {type(cfg).__name__}")
    agent_name = dict(cfg.get("agent") or {}).get("name", "sac")
    if agent_name not in AGENT_CONFIGS:
        raise ValueError(f"agent.name: expected one of {list(AGENT_CONFIGS)}, got {agent_name!r}")
    schema = OmegaConf.structured(TrainConfig)
    schema.agent = OmegaConf.structured(AGENT_CONFIGS[agent_name])
    try:
        out = OmegaConf.to_object(OmegaConf.merge(schema, cfg))
    except OmegaConfBaseException as err:
        key = getattr(err, "full_key", None) or "config"
        raise ValueError(f"{key}: {str(getattr(err, 'msg', err)).splitlines()[0]}") from None
    if out.adaptation.gate is None:
        out.adaptation.gate = dict(DEFAULT_GATE)
    _check(out, "")
    _check_budget(out)
    _check_components(out)
    from .devices import resolve_device

    resolve_device(out.device)
    return out
