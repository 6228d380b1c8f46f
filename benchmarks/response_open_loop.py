"""Benchmark: the learner's response fit on open-loop data, beside the step-response tool.

The learner fits the response to its own episodes (``training/response.py``), which are closed-loop: the
residual answers the state. This runs the fit on the step-response tool's own rollouts instead (from each
seeded start, a held step of ``±u`` on one axis at a time from step ``t0``, the always-on gate; the rows are
the first ``K`` steps from ``t0``, as the learner's are its first ``K`` gated steps) and prints one JSON line
with the fit's row ``r(lead)``, the tool's row for the same rollouts and their relative difference per axis.
Where the two agree, the fit is right on open-loop data, and a difference on the learner's episodes
(``benchmarks/response_estimate.py``) comes from the closed loop.

    .venv/bin/python benchmarks/response_open_loop.py [--t0 39] [--lead 6] [--starts 10] [overrides]
"""

from __future__ import annotations

import argparse
import json
import os

import torch

from torchrl_residual.argtypes import at_least
from torchrl_residual.training.response import HORIZON


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--t0", type=at_least(0), default=39, help="the set-point's step (gate opening)")
    parser.add_argument("--lead", type=at_least(1), default=6, help="the row compared, r(lead)")
    parser.add_argument("--starts", type=at_least(1), default=10, help="seeded starts 3000, 3001, ...")
    parser.add_argument("--u", type=float, default=0.5, help="the step, in units of the residual range")
    parser.add_argument("overrides", nargs="*", help="Hydra overrides of conf/config.yaml")
    args = parser.parse_args(argv)
    if not 0 < args.u <= 1:
        parser.error(f"--u: expected a step in (0, 1], got {args.u}")
    if args.lead > HORIZON:
        parser.error(f"--lead: expected at most the fit's horizon {HORIZON}, got {args.lead}")
    from hydra import compose, initialize_config_dir
    from tensordict.nn import TensorDictModule

    from torchrl_residual.diagnostics.step_response import _Step, step_response
    from torchrl_residual.training.envs import fit_nominal, make_training_env, residual_range
    from torchrl_residual.training.response import estimate_response, response_statistics
    from torchrl_residual.training.validation import validate_config

    conf = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "conf"))
    with initialize_config_dir(config_dir=conf, version_base="1.3"):
        cfg = compose("config", overrides=["logger=none", "adaptation=always", *args.overrides])
    cfg = validate_config(cfg)
    torch.set_num_threads(cfg.num_threads)
    env = make_training_env(cfg, fit_nominal(cfg), seed=3000)
    seeds = range(3000, 3000 + args.starts)
    statistics = []
    with torch.no_grad():
        for seed in seeds:
            for axis in range(6):
                for sign in (1.0, -1.0):
                    step = _Step(axis, sign * args.u, args.t0)
                    policy = TensorDictModule(step, ["observation", "step_count"], ["action"])
                    env.set_seed(seed)
                    rollout = env.rollout(args.t0 + HORIZON + 5, policy, break_when_any_done=False)
                    # the fit's rows: the first K steps from t0, as the gated steps of a learner's episode
                    rollout["stepped"] = (torch.arange(rollout.shape[0]) >= args.t0).float().unsqueeze(-1)
                    statistics.append(response_statistics(rollout, beta_key="stepped"))
        fit = estimate_response(statistics)[args.lead - 1]  # r(d) is row d - 1
        tool = step_response(env, residual_range(cfg.residual), seeds, args.t0, args.u)[args.lead]
    env.close(raise_if_closed=False)
    out = {
        "t0": args.t0,
        "lead": args.lead,
        "starts": args.starts,
        "fit": [round(v, 3) for v in fit.tolist()],
        "tool": [round(v, 3) for v in tool.tolist()],
        "relative": [round(f / t - 1, 3) if t else None for f, t in zip(fit.tolist(), tool.tolist())],
        "overrides": args.overrides,
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    from torchrl_residual.envs import headless_rendering

    headless_rendering()
    main()
