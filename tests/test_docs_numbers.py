"""Every measured number in the docs comes with the command that measured it.

A page is split into sections at its headings; a section whose tables report measurements (a header that
names a success rate, a time, a return or frames) must show a command (``python ...``, ``train.py``,
``make ...``, ``benchmarks/...``) in a code span or code block, its own or its parent section's. The
shipped data shown on a page is compared with the shipped files.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

DOCS = Path(__file__).resolve().parents[1] / "docs"
PAGES = [*sorted(DOCS.glob("*.md")), DOCS.parent / "README.md"]
COMMAND = re.compile(r"(python |train\.py|make [a-z]|benchmarks/|\.venv/bin/)")
MEASURED = re.compile(r"success|seconds|\bs / |\bms\b|return|frames|wall|time \(", re.IGNORECASE)


def sections(text: str) -> list[tuple[int, str, str]]:
    """``(level, heading, body)`` of each section of a Markdown page, headings inside code blocks ignored."""
    out, level, title, body, fenced = [], 0, "(top)", [], False
    for line in text.splitlines():
        if line.startswith("```"):
            fenced = not fenced
        match = None if fenced else re.match(r"(#+) (.*)", line)
        if match:
            out.append((level, title, "\n".join(body)))
            level, title, body = len(match.group(1)), match.group(2), []
        else:
            body.append(line)
    out.append((level, title, "\n".join(body)))
    return out


def shows_a_command(body: str) -> bool:
    fenced = re.findall(r"```[^\n]*\n(.*?)```", body, re.S)
    rest = re.sub(r"```.*?```", "", body, flags=re.S)
    indented = [line for line in rest.splitlines() if line.startswith("    ")]
    spans = re.findall(r"`([^`]+)`", rest)
    return any(COMMAND.search(code) for code in fenced + indented + spans)


def measured_tables(body: str) -> list[str]:
    """The header rows of the section's tables that report measurements."""
    lines = body.splitlines()
    headers = [lines[i] for i in range(len(lines) - 1)
               if lines[i].startswith("|") and lines[i + 1].startswith("|---")]  # fmt: skip
    return [h for h in headers if MEASURED.search(h)]


def unsourced(text: str) -> list[str]:
    """The headings of the sections with measured tables and no command of their own or their parent's."""
    missing, parents = [], []  # parents: [(level, shows a command)]
    for level, title, body in sections(text):
        while parents and parents[-1][0] >= level:
            parents.pop()
        own = shows_a_command(body)
        if measured_tables(body) and not own and not (parents and parents[-1][1]):
            missing.append(title)
        parents.append((level, own))
    return missing


def test_the_check_finds_a_table_without_its_command():
    table = "| gate | final eval success |\n|---|---|\n| variance | 0.9 |\n"
    assert unsourced(f"# Page\n\n## Results\n\n{table}") == ["Results"]
    assert unsourced(f"# Page\n\n## Results\n\n`python train.py seed=1`:\n\n{table}") == []
    assert unsourced(f"# Page\n\n```bash\npython train.py\n```\n\n### Table\n\n{table}") == []  # the parent's
    assert unsourced(f"# Page\n\n    python -m torchrl_residual.study\n\n## A\n\n### B\n\n{table}") == ["B"]
    assert unsourced("# Page\n\n## Options\n\n| key | default |\n|---|---|\n| eps | 0.002 |\n") == []


@pytest.mark.parametrize("page", PAGES, ids=[p.name for p in PAGES])
def test_every_measured_table_shows_its_command(page):
    assert unsourced(page.read_text()) == []


def test_the_csv_sample_rows_are_the_shipped_demonstrations():
    from torchrl_residual.demos import DEFAULT_DEMOS, load_demonstrations

    text = (DOCS / "demonstrations.md").read_text()
    block = text.split("t,x,y,z,qw,qx,qy,qz\n")[1].split("...")[0]
    demo = load_demonstrations(DEFAULT_DEMOS)[0]
    for i, row in enumerate(block.strip().splitlines()):
        t, *values = (float(v) for v in row.split(","))
        assert t == pytest.approx(float(demo.t[i]), abs=5e-3)
        shipped = [*demo.position[i].tolist(), *demo.quaternion[i].tolist()]
        assert values == pytest.approx(shipped, abs=5e-6), f"row {i}"
