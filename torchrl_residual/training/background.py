"""The evaluations of a run, in the training process or in a second one beside it.

A run evaluates its deterministic policy on the fixed starts every ``eval.every_frames`` frames and, at the
end, on the new starts (:func:`~torchrl_residual.training.evaluation.evaluate`). Nothing of the training
depends on those results: the eval env has its own seeds, and neither building it nor stepping it draws
from the global random generators. So they can run on a second core while the training goes on.

* :class:`Evaluations` runs each request at once, in this process (the toy and custom envs, a policy on a
  GPU, ``eval.background=false``).
* :class:`BackgroundEvaluations` (``env=ubongo`` on the CPU, ``eval.background=true``) builds the eval env in
  a spawned worker process and sends it the policy's weights with each request; the worker answers in
  order. The episodes are the in-process ones, float for float (``tests/test_background.py``): the same
  env, the same weights, the same arithmetic.

Both give back the results of :func:`~torchrl_residual.training.evaluation.evaluate` in the order of the
requests, each with the ``tag`` it was submitted with. TorchRL's ``torchrl.collectors.Evaluator`` is not
used: its collector takes episodes in the order they finish, not the fixed start of each episode index
that every evaluation of every run shares.
"""

from __future__ import annotations

import collections
import copy
import io
import multiprocessing
import time
import traceback
import weakref
from typing import Any

import torch

from .evaluation import evaluate

__all__ = ["Evaluations", "BackgroundEvaluations", "make_evaluations"]


class Evaluations:
    """Each request evaluated at once on ``env``; ``ready`` and ``wait`` hand the results back in order."""

    def __init__(self, env):
        self.env = env
        self._done: collections.deque = collections.deque()
        self.worker_seconds = 0.0  # seconds another process spent evaluating (none here)

    def submit(self, policy, episodes: int, seed: int, tag: Any = None) -> None:
        self._done.append((tag, evaluate(self.env, policy, episodes, seed)))

    @property
    def pending(self) -> int:
        """Requests submitted whose results were not handed back yet."""
        return len(self._done)

    def ready(self) -> list[tuple[Any, dict]]:
        """The ``(tag, result)`` of every finished request not handed back yet, oldest first."""
        out = list(self._done)
        self._done.clear()
        return out

    def wait(self) -> list[tuple[Any, dict]]:
        """Every request's ``(tag, result)`` not handed back yet, after the last has finished."""
        return self.ready()

    def close(self) -> None:
        self.env.close(raise_if_closed=False)


def _weights(policy: torch.nn.Module) -> bytes:
    """The policy's parameters and buffers, detached CPU copies, as ``torch.save`` bytes."""
    state = {k: v.detach().to("cpu", copy=True) for k, v in policy.state_dict().items()}
    buffer = io.BytesIO()
    torch.save(state, buffer)
    return buffer.getvalue()


def _serve(conn, cfg: dict, nominal, module: torch.nn.Module, batch: int | None) -> None:
    """The worker: build the eval env, then answer ``(weights, episodes, seed)`` requests until ``None``."""
    try:
        from .envs import make_training_env
        from .validation import validate_config

        config = validate_config(cfg)
        torch.set_num_threads(config.num_threads)
        env = make_training_env(config, nominal, seed=config.eval.seed, batch=batch)
    except BaseException:  # the error goes to the training process, which raises it
        conn.send(("error", traceback.format_exc()))
        return
    while True:
        try:
            request = conn.recv()
        except EOFError:  # the training process is gone
            break
        if request is None:
            break
        weights, episodes, seed = request
        try:
            t = time.perf_counter()
            module.load_state_dict(torch.load(io.BytesIO(weights), weights_only=True))
            result = evaluate(env, module, episodes, seed)
            conn.send(("result", (result, time.perf_counter() - t)))
        except BaseException:
            conn.send(("error", traceback.format_exc()))
    env.close(raise_if_closed=False)
    conn.close()


def _stop(process, conn) -> None:
    """Ask the worker to finish, then end it if it does not."""
    if process.is_alive():
        try:
            conn.send(None)
        except (BrokenPipeError, OSError):
            pass
        process.join(timeout=10)
    if process.is_alive():
        process.terminate()
        process.join(timeout=5)
    conn.close()


class BackgroundEvaluations:
    """The evaluations in a spawned worker process that holds the eval env (module doc).

    Args:
        cfg: the run's config, as a plain mapping (``to_dict``).
        nominal: the fitted :class:`~torchrl_residual.training.envs.NominalModel`.
        policy: the deterministic policy on the CPU; a copy goes to the worker once (pickled by
            ``multiprocessing``, as its arguments), its weights with each request (``torch.save`` bytes,
            loaded with ``weights_only=True``).
        batch: the eval env's batch (``None``: unbatched).

    The worker starts at once and builds its env while the training does; ``submit`` returns at once;
    ``ready`` hands back what has finished, ``wait`` blocks until every request has. A worker's error is
    raised as ``RuntimeError`` with its traceback.
    """

    def __init__(self, cfg: dict, nominal, policy: torch.nn.Module, batch: int | None):
        context = multiprocessing.get_context("spawn")  # no fork of a process with torch and GL state
        self._conn, child = context.Pipe()
        self._process = context.Process(
            target=_serve, args=(child, cfg, nominal, copy.deepcopy(policy).cpu(), batch), daemon=True,
            name="torchrl_residual-eval",
        )  # fmt: skip
        self._process.start()
        child.close()
        # a run that raises leaves no worker behind once this object is gone (close() does it at the end)
        self._finalizer = weakref.finalize(self, _stop, self._process, self._conn)
        self._tags: collections.deque = collections.deque()
        self.worker_seconds = 0.0  # seconds the worker spent evaluating

    def submit(self, policy: torch.nn.Module, episodes: int, seed: int, tag: Any = None) -> None:
        self._conn.send((_weights(policy), episodes, seed))
        self._tags.append(tag)

    @property
    def pending(self) -> int:
        return len(self._tags)

    def _receive(self) -> tuple[dict, float]:
        """The next answer: a result and the worker's seconds for it (a worker's error raised here)."""
        try:
            kind, payload = self._conn.recv()
        except EOFError:
            raise RuntimeError(
                f"the evaluation worker exited (exit code {self._process.exitcode}) before answering"
            ) from None
        if kind == "error":
            raise RuntimeError(f"the evaluation worker failed:\n{payload}")
        return payload

    def _drain(self, block: bool) -> list[tuple[Any, dict]]:
        out = []
        while self._tags and (block or self._conn.poll()):
            result, seconds = self._receive()
            self.worker_seconds += seconds
            out.append((self._tags.popleft(), result))
        return out

    def ready(self) -> list[tuple[Any, dict]]:
        return self._drain(block=False)

    def wait(self) -> list[tuple[Any, dict]]:
        return self._drain(block=True)

    def close(self) -> None:
        self._finalizer()  # runs _stop once, here or when the object goes


def _can_spawn() -> bool:
    """Whether this process can start a spawned worker: not a daemonic process (a pool's worker), and under
    one of Python's own start methods (a joblib/loky worker, as Hydra's joblib launcher runs a job in, sets
    its own, which a spawned child cannot take up)."""
    process = multiprocessing.current_process()
    method = multiprocessing.get_start_method(allow_none=True)
    return not process.daemon and method in (None, "fork", "spawn", "forkserver")


def make_evaluations(cfg, nominal, policy: torch.nn.Module | None, batch: int | None):
    """:class:`BackgroundEvaluations` of ``policy`` where ``cfg.eval.background`` holds and the run can use it
    (the MuJoCo env, the policy on the CPU, a process that may spawn one), else :class:`Evaluations` in this
    process (``policy=None``: always; the eval env's seed is ``cfg.eval.seed``, its batch ``batch``)."""
    from .config import to_dict
    from .envs import make_training_env

    background = cfg.eval.background and cfg.env.name == "ubongo" and torch.device(cfg.device).type == "cpu"
    if policy is not None and background and _can_spawn():
        return BackgroundEvaluations(to_dict(cfg), nominal, policy, batch)
    return Evaluations(make_training_env(cfg, nominal, seed=cfg.eval.seed, batch=batch))
