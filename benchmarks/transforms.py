"""Benchmark: per-step overhead of the residual transform stack (``make_residual_env``), printed as JSON.

The stack is ``ProMPNominal -> VarianceGate -> PoseComposition -> CatTensors -> RewardSum`` (plus
``DoubleToFloat``/``StepCounter`` where the env needs them). Each repeat runs, in the same process, the same
seeded loop of ``step_and_maybe_reset`` on

* the stacked env, with a zero residual (so the env receives the nominal; its env actions are recorded), and
* the bare env, replaying exactly those env actions from the same seed,

so both envs simulate the same motions and the difference is the cost of the transforms alone (holding the
current pose on the bare env instead would change the physics' cost, not only the transforms'). The two
envs are stepped alternately, step by step, and every step is timed; the overhead is the difference of
the median step times (microseconds per ``step_and_maybe_reset`` call, one batched policy step) and its
fraction of the bare step; the median of the paired per-step differences is printed too. The toy env
(``torchrl_residual.testing.PoseLagEnv``) is measured at batch 1 and 64; the Panda env
(``torchrl_residual.envs.make_env``) at batch 1 if it imports (``--no-panda`` skips it), ``steps / 2`` steps
per repeat: with the variance gate of the stack (``eps`` 1 cm: the gate opens at step 19 of the synthetic
ProMP's 80), with the gate open at every step (``panda_batch_1_gate_open``, ``eps`` 1 m: the composition
always composes a residual) and two floors set by TorchRL's machinery: the same five-transform
``TransformedEnv`` whose nominal, gate and composition are no-ops (``panda_batch_1_empty_skeleton``), and a
``TransformedEnv`` with no transform at all (``panda_batch_1_transformed_env``), the cost of any transformed
env. The Panda env is also measured batched, as ``SerialEnv(--panda-batch)`` of seeded Panda envs under the
stack (``panda_serial_64``, ``steps / 4`` steps per repeat; ``--panda-batch 0`` skips it). Each measurement
starts with 30 paired warm-up steps (5 for the serial env).

    .venv/bin/python benchmarks/transforms.py [--steps 200] [--repeats 7] [--no-panda] [--panda-batch 64]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import time
import warnings

os.environ.setdefault("MUJOCO_GL", "egl")

import torch  # noqa: E402
from torchrl.envs import CatTensors, Compose, RewardSum, SerialEnv, TransformedEnv  # noqa: E402
from torchrl.envs.transforms import Transform  # noqa: E402

from torchrl_residual.testing import PoseLagEnv, synthetic_promp  # noqa: E402
from torchrl_residual.transforms import PoseComposition, ProMPNominal, VarianceGate, make_residual_env  # noqa: E402


class _Noop(Transform):
    """A transform that does nothing: the skeleton's stand-in for nominal, gate and composition."""

    def __init__(self, inverse: bool = False):
        keys = ["action"] if inverse else []
        super().__init__(in_keys=[], out_keys=[], in_keys_inv=keys, out_keys_inv=keys)

    def _call(self, next_tensordict):
        return next_tensordict

    def _inv_call(self, tensordict):
        return tensordict

    def _reset(self, tensordict, tensordict_reset):
        return tensordict_reset


def _skeleton(env):
    """The stack's TorchRL machinery alone: same number of transforms, the three residual ones no-ops."""
    return TransformedEnv(
        env,
        Compose(
            _Noop(),
            _Noop(),
            _Noop(inverse=True),
            CatTensors(in_keys=["ee_pose"], out_key="observation", del_keys=False),
            RewardSum(),
        ),
    )


def _stack(env, promp, orientation, eps: float = 0.01):
    nominal = ProMPNominal(promp, orientation, nominal_steps=80)
    return make_residual_env(
        env,
        nominal,
        VarianceGate(eps),
        PoseComposition(0.01, 0.1),
        policy_obs_keys=("ee_pose",),
        include_phase=True,
    )


def _paired_steps_us(stacked, bare, steps: int, seed: int) -> tuple[list[float], list[float]]:
    """Per-step microseconds of the stacked env (zero residual) and of the bare env, stepped alternately.

    Both envs are seeded alike; after each stacked step the bare env receives the env action the stacked
    env's base env just received, so both simulate the same motion and reset at the same steps. Stepping
    them alternately makes the load of a shared machine hit both alike.
    """
    stacked.set_seed(seed)
    bare.set_seed(seed)
    td_s, td_b = stacked.reset(), bare.reset()
    zero = stacked.full_action_spec["action"].zero()
    dtype = bare.full_action_spec["action"].dtype
    clock = time.perf_counter
    stacked_us, bare_us = [], []
    holds = "env_action" not in stacked.observation_spec.keys()  # no composition (floors): hold the pose
    for _ in range(steps):
        td_s.set("action", td_s.get("ee_pose").to(dtype) if holds else zero)
        start = clock()
        out, td_s = stacked.step_and_maybe_reset(td_s)
        stacked_us.append((clock() - start) * 1e6)
        sent = out.get("action") if holds else out.get(("next", "env_action"))
        td_b.set("action", sent.to(dtype))
        start = clock()
        _, td_b = bare.step_and_maybe_reset(td_b)
        bare_us.append((clock() - start) * 1e6)
    return stacked_us, bare_us


def _measure(make_bare, steps, repeats, promp, orientation, wrap=None, eps: float = 0.01, warm_up: int = 30):
    """Paired timing of ``wrap(env)`` (default: the residual stack) against the bare env."""
    bare = make_bare()
    stacked = wrap(make_bare()) if wrap is not None else _stack(make_bare(), promp, orientation, eps)
    _paired_steps_us(stacked, bare, warm_up, 0)
    stacked_t, bare_t = [], []
    for seed in range(repeats):
        s, b = _paired_steps_us(stacked, bare, steps, seed)
        stacked_t += s
        bare_t += b
    b, s = statistics.median(bare_t), statistics.median(stacked_t)
    paired = statistics.median([x - y for x, y in zip(stacked_t, bare_t)])
    return {
        "bare_env_us": round(b, 1),
        "stacked_env_us": round(s, 1),
        "overhead_us": round(s - b, 1),
        "overhead_fraction": round((s - b) / b, 3),
        "median_paired_difference_us": round(paired, 1),
        "bare_p10_p90_us": [round(q, 1) for q in statistics.quantiles(bare_t, n=10)[::8]],
        "stacked_p10_p90_us": [round(q, 1) for q in statistics.quantiles(stacked_t, n=10)[::8]],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--no-panda", action="store_true")
    parser.add_argument("--panda-batch", type=int, default=64, help="SerialEnv size of the batched Panda run")
    args = parser.parse_args()
    torch.set_num_threads(1)
    warnings.simplefilter("ignore")
    promp, orientation = synthetic_promp(num_basis=10)
    results = {"torch_threads": torch.get_num_threads(), "steps": args.steps, "repeats": args.repeats}
    for batch in (1, 64):
        results[f"toy_batch_{batch}"] = _measure(
            lambda batch=batch: PoseLagEnv(batch_size=(batch,), horizon=100),
            args.steps,
            args.repeats,
            promp,
            orientation,
        )
    if not args.no_panda:
        try:
            from torchrl_residual.envs import make_env
        except Exception as err:  # the Panda env is optional here
            results["panda"] = f"unavailable: {type(err).__name__}: {err}"
        else:
            steps = max(20, args.steps // 2)
            results["panda_batch_1"] = _measure(
                lambda: make_env(seed=0), steps, args.repeats, promp, orientation
            )
            results["panda_batch_1_gate_open"] = _measure(  # beta = 1 at every step: the residual always acts
                lambda: make_env(seed=0), steps, args.repeats, promp, orientation, eps=1.0
            )
            results["panda_batch_1_empty_skeleton"] = _measure(
                lambda: make_env(seed=0), steps, args.repeats, promp, orientation, wrap=_skeleton
            )
            results["panda_batch_1_transformed_env"] = _measure(
                lambda: make_env(seed=0), steps, args.repeats, promp, orientation, wrap=TransformedEnv
            )
            n = args.panda_batch
            if n > 0:
                results[f"panda_serial_{n}"] = _measure(
                    lambda: SerialEnv(n, [lambda i=i: make_env(seed=i) for i in range(n)]),
                    max(10, args.steps // 4),
                    args.repeats,
                    promp,
                    orientation,
                    warm_up=5,
                )
    print(json.dumps(results, indent=2))


if __name__ == "__main__":
    main()
