"""Resuming a run: the run's own config, with only the changes that keep it the same experiment.

A resumed run continues the experiment its checkpoint holds, so it takes the config stored there, not the
new command line's. The command line may change only :data:`SAFE_KEYS`: the frame budget (to extend a
run), the evaluation interval, the logger, the progress bar and the device (to continue on another
machine). Any other key it sets to a value the run did not have is refused, naming the keys, before
anything in the run directory is touched.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from typing import Any

from .validation import UsageError

__all__ = ["SAFE_KEYS", "override_keys", "resumed_config"]

#: Dotted keys (and the subtrees under them) a resumed run may change.
SAFE_KEYS = ("total_frames", "eval.every_frames", "logger", "progress", "device", "resume")


def override_keys(overrides: Iterable[str]) -> list[str]:
    """The config keys a Hydra command line sets: ``env=toy`` -> ``env``, ``+a.b=1`` -> ``a.b``.

    Examples:
        >>> override_keys(["env=toy", "+agent.noise=0.2", "~eval.video", "hydra.run.dir=x", "seed=1"])
        ['env', 'agent.noise', 'eval.video', 'seed']
    """
    keys = []
    for override in overrides:
        key = override.split("=", 1)[0].lstrip("+~")
        if key and not key.startswith("hydra.") and key != "hydra":
            keys.append(key.split("@", 1)[0])
    return keys


def _leaves(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict) and tree:
        out = {}
        for key, value in tree.items():
            out.update(_leaves(value, f"{prefix}.{key}" if prefix else str(key)))
        return out
    return {prefix: tree}


def _is_safe(key: str) -> bool:
    return any(key == safe or key.startswith(safe + ".") for safe in SAFE_KEYS)


def resumed_config(stored: dict, requested: dict, changed: Sequence[str] | None = None) -> dict:
    """The config a resumed run continues with: ``stored``, with the safe keys the command line changed.

    Args:
        stored: the run's own resolved config (the checkpoint's ``config``).
        requested: the new command line's resolved config.
        changed: the keys the command line set (:func:`override_keys`); ``None`` compares every key, as when
            :func:`~torchrl_residual.training.train` is called with a config directly.

    Raises:
        UsageError: (a ``ValueError``) naming every key that differs from the run's own value and is not in
            :data:`SAFE_KEYS`.

    Examples:
        >>> run = {"seed": 0, "total_frames": 300, "env": {"name": "toy"}}
        >>> resumed_config(run, {"seed": 0, "total_frames": 400, "env": {"name": "ubongo"}}, ["total_frames"])
        {'seed': 0, 'total_frames': 400, 'env': {'name': 'toy'}}
    """
    new, old = _leaves(requested), _leaves(stored)
    keys = (
        list(new)
        if changed is None
        else [k for k in new if any(k == c or k.startswith(c + ".") for c in changed)]
    )
    differing = [k for k in keys if not _is_safe(k) and new[k] != old.get(k)]
    if differing:
        shown = ", ".join(f"{k} (run: {old.get(k)!r}, now: {new[k]!r})" for k in differing)
        raise UsageError(
            f"resume: the command line changes the run's config: {shown}. A resumed run keeps its own "
            f"config; only {', '.join(SAFE_KEYS[:-1])} may change (start a new run for anything else)"
        )
    merged = {**stored}
    for key in keys:
        if _is_safe(key) and new[key] != old.get(key):
            _set(merged, key, new[key])
    return merged


def _set(tree: dict, key: str, value: Any) -> None:
    *parents, last = key.split(".")
    for part in parents:
        tree[part] = dict(tree.get(part) or {})
        tree = tree[part]
    tree[last] = value
