"""Every ``Examples:`` block in the package's docstrings runs as a doctest."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import pytest
import torch

import torchrl_residual


def _modules_with_examples() -> list[str]:
    names = [m.name for m in pkgutil.walk_packages(torchrl_residual.__path__, "torchrl_residual.")]
    finder = doctest.DocTestFinder(exclude_empty=True)
    found = []
    for name in sorted(names):
        module = importlib.import_module(name)
        tests = finder.find(module, name)
        if any(t.examples and t.filename == module.__file__ for t in tests):
            found.append(name)
    return found


MODULES = _modules_with_examples()


def test_the_public_api_has_examples():
    packages = {name.split(".")[1] for name in MODULES}
    assert {"envs", "promp", "demos", "transforms", "training"} <= packages


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    tests = finder.find(module, name, globs={"torch": torch, **vars(module)})
    for test in tests:
        if test.examples and test.filename == module.__file__:  # not what the module re-exports
            runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.attempted > 0 and result.failed == 0, f"{result.failed} of {result.attempted}: {name}"
