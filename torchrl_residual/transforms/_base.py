"""Shared plumbing of the residual transforms: spec registration, reset masks, key checks.

TorchRL conventions this module encodes once, so the transforms do not rediscover them:

* ``Transform._reset`` does not call ``_call`` (pytorch/rl#2595): forward writers call it themselves.
* Every key a transform writes is declared in the observation spec; per-env state is also declared in
  the state spec, so ``SerialEnv``/``ParallelEnv`` ship it to their workers and ``TransformedEnv._reset``
  keeps it.
* On a partial reset the framework (``EnvBase._update_during_reset``) keeps the rows that are not reset,
  so a transform may write fresh values for every row; the private ``"_reset"`` mask is read only in
  :func:`reset_mask`, for transforms that want to skip expensive work on rows that are not reset.
* Inverse-only transforms (``InverseComposition``) declare the agent's action spec in
  ``transform_action_spec`` (it receives the ``Composite``, not the leaf) and leave the forward path alone.
* Only flat keys (``"action"``, ``"done"``) are supported, not MARL nested keys.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, Composite, TensorSpec, Unbounded
from torchrl.envs.transforms import Transform

__all__ = [
    "reset_mask",
    "require_key",
    "check_spec_key",
    "caller_stacklevel",
    "StateWriter",
    "InverseComposition",
]


def reset_mask(tensordict: TensorDictBase | None, batch_size: torch.Size) -> torch.Tensor:
    """Rows being reset, ``[*B]`` bool: the private ``"_reset"`` entry, or all rows when it is absent."""
    mask = None if tensordict is None else tensordict.get("_reset", None)
    if mask is None:
        return torch.ones(batch_size, dtype=torch.bool)
    mask = mask.reshape(*batch_size, -1).any(-1) if len(batch_size) else mask.reshape(-1).any()
    return mask


def require_key(
    tensordict: TensorDictBase, key: str, owner: str, last_dim: int | None = None
) -> torch.Tensor:
    """``tensordict[key]``, or a ``ValueError`` naming ``owner``, the key and the shapes."""
    value = tensordict.get(key, None)
    if value is None:
        raise ValueError(
            f"{owner}: key {key!r} is missing from the tensordict "
            f"(keys: {sorted(map(str, tensordict.keys()))}); "
            "put the transform that writes it earlier in the Compose"
        )
    if last_dim is not None and value.shape[-1:] != (last_dim,):
        raise ValueError(f"{owner}: {key!r} must have shape [*B, {last_dim}], got {tuple(value.shape)}")
    return value


def caller_stacklevel() -> int:
    """The ``stacklevel`` that attributes a warning to the first caller outside torch, tensordict, TorchRL
    and this package's transforms (a transform's hooks run several frames deep inside TorchRL)."""
    inside = ("torch", "tensordict", "torchrl", "torchrl_residual.transforms")
    frame, level = sys._getframe(1), 1  # the frame that calls warnings.warn is level 1
    while frame is not None:
        module = frame.f_globals.get("__name__", "")
        if not any(module == name or module.startswith(name + ".") for name in inside):
            return level
        frame, level = frame.f_back, level + 1
    return 1


def check_spec_key(spec: Composite, key: str, owner: str, last_dim: int | None = None) -> TensorSpec:
    """Spec-time version of :func:`require_key`: the leaf spec of ``key``, shape-checked."""
    if key not in spec.keys(True, True):
        raise ValueError(
            f"{owner}: key {key!r} is not in the observation spec (keys: {sorted(map(str, spec.keys()))}); "
            "put the transform that writes it earlier in the Compose"
        )
    leaf = spec[key]
    if last_dim is not None and leaf.shape[-1:] != (last_dim,):
        raise ValueError(
            f"{owner}: {key!r} must have shape [*B, {last_dim}], got spec shape {tuple(leaf.shape)}"
        )
    return leaf


class StateWriter(Transform):
    """Base of the forward transforms that write observations (and optionally per-env state).

    Subclasses implement :meth:`_new_specs` (``{key: spec}`` for batch shape ``shape``) and
    :meth:`_write` (fill those keys in a tensordict); keys named in ``state_keys`` are also declared as state.
    Reset and step both go through :meth:`_write`; subclasses that carry state override ``_reset``/``_step``.
    """

    state_keys: tuple[str, ...] = ()

    def _new_specs(self, shape: torch.Size, device) -> Mapping[str, TensorSpec]:
        raise NotImplementedError

    def _write(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(next_tensordict)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict_reset)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._write(tensordict)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        for key, spec in self._new_specs(observation_spec.shape, observation_spec.device).items():
            observation_spec[key] = spec
        return observation_spec

    def transform_input_spec(self, input_spec: Composite) -> Composite:
        input_spec = super().transform_input_spec(input_spec)
        if not self.state_keys:
            return input_spec
        if input_spec["full_state_spec"] is None:
            input_spec["full_state_spec"] = Composite(shape=input_spec.shape, device=input_spec.device)
        specs = self._new_specs(input_spec.shape, input_spec.device)
        for key in self.state_keys:
            input_spec["full_state_spec", key] = specs[key].clone()
        return input_spec


def as_like(tensor: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """``tensor`` in ``like``'s dtype and device (itself when it already is)."""
    return tensor if tensor.dtype == like.dtype and tensor.device == like.device else tensor.to(like)


class InverseComposition(Transform):
    """Base of the inverse-only compositions: the agent's action in, the env's action out.

    It declares the policy-side action spec ``Bounded(-1, 1)`` (subclasses give its size), keeps the env
    action's bounds, records the env action under ``record_key`` on reset and step, and checks the gate's
    keys at spec time. Subclasses implement :meth:`compose`.
    """

    def __init__(self, action_key: str, record_key: str | None, alpha_key: str | None, beta_key: str | None):
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=[action_key], out_keys_inv=[action_key])
        self.action_key, self.record_key = action_key, record_key
        self.alpha_key, self.beta_key = alpha_key, beta_key
        self._low = self._high = None

    # -- specs ------------------------------------------------------------------------------------------
    def _policy_dim(self, env_leaf) -> int:
        raise NotImplementedError

    def _check_env_leaf(self, env_leaf) -> None:
        pass

    def _read_bounds(self, env_leaf) -> None:
        space = getattr(env_leaf, "space", None)
        if space is not None and hasattr(space, "low"):
            self._low, self._high = space.low.clone(), space.high.clone()

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        env_leaf = action_spec[self.action_key]
        self._check_env_leaf(env_leaf)
        self._read_bounds(env_leaf)
        action_spec[self.action_key] = Bounded(
            -1.0,
            1.0,
            shape=(*env_leaf.shape[:-1], self._policy_dim(env_leaf)),
            dtype=env_leaf.dtype,
            device=env_leaf.device,
        )
        return action_spec

    def _env_leaf(self):
        return self.parent.full_action_spec[self.action_key] if self.parent is not None else None

    def _check_obs_spec(self, observation_spec: Composite) -> None:
        for key in (self.alpha_key, self.beta_key):
            if key is not None:
                check_spec_key(observation_spec, key, type(self).__name__, 1)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        self._check_obs_spec(observation_spec)
        if self.record_key is not None:
            env_leaf = self._env_leaf()
            dim = env_leaf.shape[-1] if env_leaf is not None else self._record_dim()
            observation_spec[self.record_key] = Unbounded(
                shape=(*observation_spec.shape, dim), dtype=torch.float32, device=observation_spec.device
            )
        return observation_spec

    def _record_dim(self) -> int:
        raise NotImplementedError

    def _bounds(self, like: torch.Tensor) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """The env action's ``(low, high)`` in ``like``'s dtype, ``(None, None)`` for an unbounded action."""
        if self._low is None and self.parent is not None:
            self._read_bounds(self._env_leaf())
        if self._low is None:
            return None, None
        return as_like(self._low, like), as_like(self._high, like)

    def _gate(self, tensordict: TensorDictBase, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(alpha, beta)`` ``[*B, 1]`` in ``like``'s dtype; a key set to ``None`` reads as 1."""
        name = type(self).__name__
        if self.alpha_key is None or self.beta_key is None:
            one = torch.ones((*like.shape[:-1], 1), dtype=like.dtype, device=like.device)
        alpha = (
            one if self.alpha_key is None else as_like(require_key(tensordict, self.alpha_key, name, 1), like)
        )
        beta = (
            one if self.beta_key is None else as_like(require_key(tensordict, self.beta_key, name, 1), like)
        )
        return alpha, beta

    # -- forward path: only the record -------------------------------------------------------------------
    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.record_key is not None:  # tensordict is what the base env received (post-inverse)
            next_tensordict.set(self.record_key, tensordict.get(self.action_key).to(torch.float32))
        return next_tensordict

    def _reset_record(self, tensordict_reset: TensorDictBase) -> torch.Tensor:
        raise NotImplementedError

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self.record_key is not None:
            tensordict_reset.set(self.record_key, self._reset_record(tensordict_reset).to(torch.float32))
        return tensordict_reset

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return tensordict

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        residual = require_key(tensordict, self.action_key, type(self).__name__)
        return tensordict.set(self.action_key, self.compose(tensordict, residual))

    def compose(self, tensordict: TensorDictBase, residual: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError
