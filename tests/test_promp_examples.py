"""The ``Examples:`` blocks of the promp and demos docstrings run as doctests."""

import doctest
import importlib

import pytest
import torch

MODULES = [
    "torchrl_residual.promp.basis",
    "torchrl_residual.promp.promp",
    "torchrl_residual.promp.orientation",
    "torchrl_residual.promp.plot",
    "torchrl_residual.demos.demonstration",
    "torchrl_residual.demos.dataset",
    "torchrl_residual.demos.demonstrator",
    "torchrl_residual.demos.region",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    tests = [t for t in finder.find(module, name, globs={"torch": torch, **vars(module)}) if t.examples]
    for test in tests:
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"
