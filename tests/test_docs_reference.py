"""The docs' generated pages cover the code: every config key and group option, every public module."""

from __future__ import annotations

import dataclasses
import importlib.util
import sys
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"


def _ext(name: str):
    spec = importlib.util.spec_from_file_location(name, DOCS / "_ext" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def _keys(cls, prefix: str) -> list[str]:
    keys = []
    for f in dataclasses.fields(cls):
        default = f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
        if dataclasses.is_dataclass(default):
            keys += _keys(type(default), f"{prefix}{f.name}.")
        else:
            keys.append(f"{prefix}{f.name}")
    return keys


def test_the_configuration_reference_lists_every_key_group_option_and_check():
    from torchrl_residual.training import config as C

    page = _ext("configref").render()
    expected = _keys(C.TrainConfig, "")
    for cls in C.AGENT_CONFIGS.values():
        expected += _keys(cls, "agent.")
    for key in expected:
        assert f"| `{key}` |" in page, key
    for path in (DOCS.parent / "conf").glob("*/*.yaml"):
        assert f"| `{path.parent.name}` | `{path.stem}`" in page, path
        assert f"../../conf/{path.parent.name}/{path.name}" in page  # the file itself, included
    assert "| `agent.lr` | float | `0.0003` | > 0 |" in page  # SAC's Adam: default and range from the schema
    assert "| `agent.target.reference` | str | `interest_goal` | one of `interest_goal`, `ee_goal`" in page


def test_the_api_reference_has_a_page_per_package_and_documents_each_export(tmp_path):
    apiref = _ext("apiref")
    transforms = apiref.page("Transforms", "torchrl_residual.transforms")
    assert transforms.startswith("Transforms\n==========\n\n.. automodule:: torchrl_residual.transforms\n")
    # a package's exports are documented once, under the package: its modules do not repeat them
    assert ":members: VarianceGate" not in transforms and "torchrl_residual.transforms.gates" in transforms
    import torchrl_residual

    packages = {
        p.name for p in Path(torchrl_residual.__file__).parent.iterdir() if (p / "__init__.py").exists()
    }
    covered = {name.rsplit(".", 1)[-1] for _, name in apiref.PAGES}
    assert packages <= covered, packages - covered
