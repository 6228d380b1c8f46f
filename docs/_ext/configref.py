"""Sphinx extension: writes ``_generated/configuration.md``, the reference of every Hydra group and key.

Built from the sources at every build, so it cannot go stale: the groups are the files under ``conf/``, the
keys, types, defaults and range checks come from the dataclasses of
:mod:`torchrl_residual.training.config` (their field metadata, :func:`bounded` and :func:`one_of`), the
meaning from the comment that follows a field in the dataclass or its key in the YAML file.
"""

from __future__ import annotations

import dataclasses
import inspect
import io
import re
import tokenize
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[2]
CONF = ROOT / "conf"


def field_comments(cls: type) -> dict[str, str]:
    """``{field: comment}`` of a dataclass from its source: the comment at the end of a field's line, or
    else the comment line right above it."""
    lines = inspect.getsource(cls).splitlines()
    comments = {}
    for tok in tokenize.generate_tokens(io.StringIO("\n".join(lines) + "\n").readline):
        if tok.type != tokenize.COMMENT:
            continue
        row = tok.start[0] - 1  # 0-based line of the comment
        text = re.sub(r"noqa: \S+ \(OmegaConf\);? ?", "", tok.string.lstrip("#").strip()).strip()
        own_line = lines[row].strip().startswith("#")
        target = lines[row + 1] if own_line and row + 1 < len(lines) else lines[row]
        name = target.strip().split(":")[0]
        if name.isidentifier() and text and (name not in comments or not own_line):
            comments[name] = text
    return comments


def yaml_comments(path: Path) -> dict[str, str]:
    """``{dotted key: trailing comment}`` of a YAML file of this project's plain layout."""
    out, stack = {}, []
    for line in path.read_text().splitlines():
        m = re.match(r"^( *)([A-Za-z_][\w.]*):(.*)$", line)
        if not m:
            continue
        indent, key, rest = len(m.group(1)), m.group(2), m.group(3)
        stack = [(i, k) for i, k in stack if i < indent] + [(indent, key)]
        if "#" in rest:
            out[".".join(k for _, k in stack)] = rest.split("#", 1)[1].strip()
    return out


def _check(f: dataclasses.Field) -> str:
    meta = f.metadata
    if "choices" in meta:
        return "one of " + ", ".join(f"`{c}`" for c in meta["choices"])
    if "bounds" in meta:
        gt, ge, lt, le = meta["bounds"]
        signs = zip(("> ", ">= ", "< ", "<= "), (gt, ge, lt, le))
        return ", ".join(f"{sign}{bound:g}" for sign, bound in signs if bound is not None)
    if meta.get("widths"):
        return "positive integers"
    return ""


def _default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _type(f: dataclasses.Field) -> str:
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    return re.sub(r"^Optional\[(.*)\]$", r"\1 or null", t)


def _cell(text: str) -> str:
    return str(text).replace("|", "\\|").replace("\n", " ")


def _plain(text: str) -> str:
    """A docstring's Sphinx roles as Markdown code: ``:func:`~a.b``` -> ```b```."""
    text = re.sub(r":\w+:`~?([\w.]*?\.)?([\w]+)`", r"`\2`", text)
    return text.replace("``", "`")


def key_table(cls: type, prefix: str, yaml_notes: dict[str, str]) -> list[str]:
    """One Markdown table of the plain keys of ``cls`` (nested dataclasses get their own tables)."""
    notes = {}
    for base in reversed(cls.__mro__[:-1]):  # inherited fields keep their comments
        if dataclasses.is_dataclass(base):
            notes.update(field_comments(base))
    rows = ["| key | type | default | check | meaning |", "|---|---|---|---|---|"]
    for f in dataclasses.fields(cls):
        default = _default(f)
        if dataclasses.is_dataclass(default):
            continue
        key = f"{prefix}{f.name}"
        meaning = yaml_notes.get(key) or notes.get(f.name, "")
        shown = "null" if default is None else str(default).lower() if isinstance(default, bool) else default
        cells = [f"`{key}`", _cell(_type(f)), f"`{_cell(shown)}`", _cell(_check(f)), _cell(meaning)]
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def _summary(path: Path) -> str:
    """The file's opening comment (the lines before its first key), as one line."""
    lines = []
    for line in path.read_text().splitlines():
        if not line.startswith("#"):
            break
        if not line.startswith("# @package"):
            lines.append(line.lstrip("#").strip())
    return " ".join(lines)


def _agent_notes(name: str) -> dict[str, str]:
    """The comments of ``conf/agent/<name>.yaml`` by full key (``# @package _global_`` files name it)."""
    notes = yaml_comments(CONF / "agent" / f"{name}.yaml")
    return {k if k.startswith(("agent.", "residual.")) else f"agent.{k}": v for k, v in notes.items()}


def render() -> str:
    from torchrl_residual.training import config as C

    top = yaml_comments(CONF / "config.yaml")
    out = [
        "# Configuration reference",
        "",
        "`python train.py` composes `conf/config.yaml` with one option of each group (`group=option`)",
        "and any key overrides (`key=value`, dotted for nested keys: `agent.target.gain=0.5`). The",
        "composed config is checked once at start-up (`training.validation.validate_config`): a wrong",
        "type, a value out of range, an unknown key or an inconsistent pair raises a `ValueError` that",
        "names the key. `python train.py --cfg job` prints the composed config. This page is generated",
        "from `conf/` and `torchrl_residual/training/config.py` at every docs build.",
        "",
        "## Groups",
        "",
        "| group | option | what it is |",
        "|---|---|---|",
    ]
    defaults = dict(re.findall(r"^\s+- (\w+): (\w+)", (CONF / "config.yaml").read_text(), re.M))
    for group in sorted(p.name for p in CONF.iterdir() if p.is_dir()):
        for path in sorted((CONF / group).glob("*.yaml")):
            mark = " (default)" if defaults.get(group) == path.stem else ""
            out.append(f"| `{group}` | `{path.stem}`{mark} | {_cell(_summary(path))} |")
    sections = [
        ("Top level", C.TrainConfig, "", top),
        ("`promp`", C.PrompConfig, "promp.", top),
        ("`residual`", C.ResidualConfig, "residual.", top),
        ("`collector`", C.CollectorConfig, "collector.", top),
        ("`eval`", C.EvalConfig, "eval.", top),
        ("`checkpoint`", C.CheckpointConfig, "checkpoint.", top),
        ("`adaptation` (set by the `adaptation=` option)", C.AdaptationConfig, "adaptation.", {}),
        ("`env` (set by the `env=` option)", C.EnvSelection, "env.", {}),
        ("`env.video`", C.VideoConfig, "env.video.", {}),
        ("`logger` (set by the `logger=` option)", C.LoggerConfig, "logger.", {}),
    ]
    for name, cls in C.AGENT_CONFIGS.items():
        sections.append((f"`agent` under `agent={name}`", cls, "agent.", _agent_notes(name)))
    sections.append(("`agent.target` (directional learners)", C.TargetConfig, "agent.target.",
                     _agent_notes("directional")))  # fmt: skip
    out += [
        "",
        "## Keys",
        "",
        "Defaults are the schema's; a group option's file may set others (the files below).",
    ]
    for title, cls, prefix, notes in sections:
        doc = inspect.getdoc(cls) or ""
        summary = (
            "" if doc.startswith(cls.__name__ + "(") else _plain(doc.split("\n\n")[0].replace("\n", " "))
        )
        name = f"`{cls.__module__}.{cls.__qualname__}`"
        out += ["", f"### {title}", "", name + (f": {summary}" if summary else ""), ""]
        out += key_table(cls, prefix, notes)
    out += [
        "",
        "`env.config` goes to `torchrl_residual.envs.UbongoEnvConfig.from_dict` (`env=ubongo`, every key in",
        "the {doc}`API reference <api/envs>`) or to `PoseLagEnv`'s keyword arguments (`env=toy`).",
        "",
        "## The files",
        "",
    ]
    for path in [CONF / "config.yaml", *sorted(CONF.glob("*/*.yaml"))]:
        rel = path.relative_to(ROOT)
        out += [f"### `{rel}`", "", f"```{{literalinclude}} ../../{rel}", ":language: yaml", "```", ""]
    return "\n".join(out) + "\n"


def write(app=None) -> Path:
    target = Path(__file__).resolve().parents[1] / "_generated" / "configuration.md"
    target.parent.mkdir(exist_ok=True)
    text = render()
    if not target.exists() or target.read_text() != text:  # unchanged: no rebuild of the page
        target.write_text(text)
    return target


def setup(app):
    app.connect("builder-inited", write)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
