"""Sphinx configuration of the torchrl-residual docs (``make docs``: ``sphinx -W``, docs/_build/html)."""

from __future__ import annotations

import os
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parent
sys.path.insert(0, str(DOCS / "_ext"))
os.environ.setdefault("MUJOCO_GL", "egl")

project = "torchrl-residual"
author = "torchrl-residual contributors"
copyright = "2026, torchrl-residual contributors"  # noqa: A001 (Sphinx's name)
release = version = "0.1.0"

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.napoleon",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "myst_parser",
    "configref",
    "apiref",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
root_doc = "index"
# the report's own tables (results/, results/default/): shown in results.md
exclude_patterns = ["_build", "examples/*.py", "results/*.md", "results/*/*.md"]

myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence"]
myst_heading_anchors = 4  # [text](page.md#a-heading) links resolve

# the API pages (docs/_ext/apiref.py) name each module's members; a package documents its __all__
autodoc_default_options = {"members": True, "show-inheritance": True}
autodoc_member_order = "bysource"
autodoc_typehints = "description"
autodoc_class_signature = "separated"
napoleon_google_docstring = True
napoleon_numpy_docstring = False
napoleon_use_ivar = True  # "Attributes:" as fields, not a second description of each dataclass field


html_theme = "furo"
html_title = "torchrl-residual"
html_static_path = []
