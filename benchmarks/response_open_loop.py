"""Benchmark: the learner's response fit on open-loop data, beside the step-response tool.

The learner fits the response to its own episodes (``training/response.py``), which are closed-loop: the
residual answers the state. This runs the fit on the step-response tool's own rollouts instead (from each
seeded start, a held step of ``±u`` on one axis at a time from step ``t0``, the always-on gate; the rows are
the first ``K`` steps from ``t0``, as the learner's are its first ``K`` gated steps) and prints one JSON line
with the fit's row ``r(lead)``, the tool's row from the same rollouts and their relative difference per axis.
Where the two agree, the fit is right on open-loop data, and a difference on the learner's episodes
(``benchmarks/response_estimate.py``) comes from the closed loop.

    .venv/bin/python benchmarks/response_open_loop.py [--t0 39] [--lead 6] [--starts 10] [overrides]
"""

from __future__ import annotations

import argparse
import json

import torch

from torchrl_residual.argtypes import at_least
from torchrl_residual.training.response import HORIZON


def main(argv: list[str] | None = None) -> dict:
    from torchrl_residual.diagnostics.step_response import (
        add_step_arguments,
        response_env,
        step_curve,
        step_rollouts,
    )
    from torchrl_residual.training.response import estimate_response, response_statistics

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lead", type=at_least(1), default=6, help="the row compared, r(lead)")
    add_step_arguments(parser, t0=39, starts=10)
    args = parser.parse_args(argv)
    if args.lead > HORIZON:
        parser.error(f"--lead: expected at most the fit's horizon {HORIZON}, got {args.lead}")
    _, env, max_delta = response_env(args, parser)
    with torch.no_grad():
        try:
            horizon, rollouts = step_rollouts(env, range(3000, 3000 + args.starts), args.t0, args.u)
        except ValueError as err:
            parser.error(str(err))
        statistics = []
        for (_, axis, _), rollout in rollouts.items():
            if axis is None:  # the tool's reference; the fit takes the stepped rollouts
                continue
            # the fit's rows: the first K steps from t0, as the gated steps of a learner's episode
            rollout["stepped"] = (torch.arange(rollout.shape[0]) >= args.t0).float().unsqueeze(-1)
            statistics.append(response_statistics(rollout, beta_key="stepped"))
        fit = estimate_response(statistics)[args.lead - 1]  # r(d) is row d - 1
        tool = step_curve(rollouts, max_delta, args.t0, args.u, horizon)[args.lead]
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
