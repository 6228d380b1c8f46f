"""Sphinx extension: writes ``_generated/api/*.rst``, the API reference, from the package's modules.

One page per subpackage. A package's public names (its ``__all__``) are documented under the package, as
users import them (``torchrl_residual.transforms.VarianceGate``), so the docstrings' cross-references to
them resolve; each module then documents what it defines that the package does not export. New modules
appear without editing the docs; ``_`` modules are documented only when a package exports from them.
"""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from pathlib import Path

PACKAGE = "torchrl_residual"
#: The pages: (title, package or module), in reading order.
PAGES = [
    ("Quaternions and poses", "torchrl_residual.geometry"),
    ("The ProMP", "torchrl_residual.promp"),
    ("Demonstrations", "torchrl_residual.demos"),
    ("Transforms: nominal, gates, composition", "torchrl_residual.transforms"),
    ("The simulated Panda", "torchrl_residual.envs"),
    ("Training", "torchrl_residual.training"),
    ("Diagnostics", "torchrl_residual.diagnostics"),
    ("The study, the report, the toy env", "torchrl_residual.study"),
]
EXTRA_MODULES = {"torchrl_residual.study": ["torchrl_residual.report", "torchrl_residual.testing"]}


def _defined_here(module) -> list[str]:
    """The public names ``module`` defines itself (its ``__all__`` or its own classes and functions)."""
    names = getattr(module, "__all__", None)
    if names is None:
        names = [n for n, v in vars(module).items() if not n.startswith("_")
                 and (inspect.isclass(v) or inspect.isfunction(v))]  # fmt: skip
    here = module.__name__
    return [n for n in names if getattr(getattr(module, n, None), "__module__", here) == here]


def _heading(text: str, char: str) -> list[str]:
    return [text, char * len(text), ""]


def page(title: str, name: str) -> str:
    root = importlib.import_module(name)
    lines = _heading(title, "=")
    exported = set(getattr(root, "__all__", []))
    lines += [f".. automodule:: {name}", ""]  # the package's own docstring and its __all__
    if hasattr(root, "__path__"):
        modules = [m.name for m in pkgutil.walk_packages(root.__path__, f"{name}.")]
    else:
        modules = []
    modules += EXTRA_MODULES.get(name, [])
    for sub in modules:
        module = importlib.import_module(sub)
        own = [n for n in _defined_here(module) if n not in exported]
        if sub.rsplit(".", 1)[-1].startswith("_") and not own:
            continue
        skip = sorted(set(getattr(module, "__all__", [])) - set(own))
        lines += _heading(f"``{sub}``", "-")
        lines += [f".. automodule:: {sub}", "   :members: " + ", ".join(own) if own else "   :no-members:"]
        if skip and own:
            lines.append("   :exclude-members: " + ", ".join(skip))
        lines.append("")
    return "\n".join(lines) + "\n"


def write(app=None) -> Path:
    out = Path(__file__).resolve().parents[1] / "_generated" / "api"
    out.mkdir(parents=True, exist_ok=True)
    index = _heading("API reference", "=") + [
        "Generated from the docstrings (``sphinx.ext.autodoc``, ``napoleon``); each package's public names",
        "are documented under the package, the way they are imported.",
        "",
        ".. toctree::",
        "   :maxdepth: 2",
        "",
    ]
    for title, name in PAGES:
        stem = name.rsplit(".", 1)[-1]
        index.append(f"   {stem}")
        text = page(title, name)
        path = out / f"{stem}.rst"
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
    text = "\n".join(index) + "\n"
    if not (out / "index.rst").exists() or (out / "index.rst").read_text() != text:
        (out / "index.rst").write_text(text)
    return out


def setup(app):
    app.connect("builder-inited", write)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
