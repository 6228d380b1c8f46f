"""The ablation report of a study made with ``--sweep KEY=...``: success against the swept value.

    python -m torchrl_residual.report runs/eps --ablation adaptation.gate.eps --out docs/results

:func:`write_ablation` writes ``ablation_<KEY>.png`` and ``.md``: per learner and strategy, the final eval
and the last 20 training episodes' success (mean +- std over seeds) against ``KEY``'s value, and the median
step at which the gate opens.
"""

from __future__ import annotations

import statistics
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from torchrl_residual.runs import Run, cell, load_runs, mean_std  # noqa: E402

__all__ = ["config_value", "write_ablation"]


def config_value(run: Run, key: str):
    """The value of the dotted ``key`` in a run's resolved config."""
    node = run.summary["config"]
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ValueError(f"report: --ablation {key}: {run.path} has no such config key")
        node = node[part]
    return node


def _ablation_row(value, members: list[Run]) -> dict:
    last20 = [r.summary.get("train/success_last20") for r in members]
    opens = [r.summary.get("eval/gate_open_step") for r in members]
    return {
        "value": value,
        "seeds": len(members),
        "final": mean_std([r.summary["eval/success_rate"] for r in members]),
        "train_last20": None if None in last20 else mean_std(last20),
        "gate_open_step": None if None in opens else statistics.median(opens),
    }


def write_ablation(study: Path, key: str, out: Path) -> dict[str, list[dict]]:
    """The ablation over ``key``: per learner and strategy, one row per value (mean +- std over seeds)."""
    study, out = Path(study), Path(out)
    learners = load_runs(study, check_budgets=False)
    out.mkdir(parents=True, exist_ok=True)
    tables: dict[str, list[dict]] = {}
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    lines = [f"# Ablation over {key} ({study})", "", f"![ablation](ablation_{key}.png)", "",
             f"| learner | strategy | {key} | seeds | final eval success | training success, last 20 | "
             "gate opens at step |", "|---|---|---|---|---|---|---|"]  # fmt: skip
    for agent, strategies in sorted(learners.items()):
        for strategy, runs in sorted(strategies.items()):
            by_value: dict = defaultdict(list)
            for run in runs:
                by_value[config_value(run, key)].append(run)
            rows = tables[f"{agent}/{strategy}"] = [_ablation_row(v, m) for v, m in sorted(by_value.items())]
            for r in rows:
                lines.append(f"| {agent} | {strategy} | {r['value']} | {r['seeds']} | {cell(r['final'])} | "
                             f"{cell(r['train_last20'])} | {r['gate_open_step']} |")  # fmt: skip
            mean, std = np.array([r["final"] for r in rows]).T
            ax.errorbar([float(r["value"]) for r in rows], mean, yerr=std, marker="o", capsize=3,
                        label=f"{agent} {strategy}")  # fmt: skip
    ax.set_xlabel(key)
    ax.set_ylabel("final eval success")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f"ablation_{key}.png", dpi=110)
    plt.close(fig)
    (out / f"ablation_{key}.md").write_text("\n".join(lines) + "\n")
    return tables
