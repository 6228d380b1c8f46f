"""The ``Examples:`` blocks of the envs docstrings run as doctests."""

import doctest
import importlib

import pytest

MODULES = [
    "torchrl_residual.envs.gains",
    "torchrl_residual.envs.impedance_law",
    "torchrl_residual.envs.poses",
    "torchrl_residual.envs.scene",
    "torchrl_residual.envs.controller",
    "torchrl_residual.envs.config",
    "torchrl_residual.envs.task",
    "torchrl_residual.envs.environment",
    "torchrl_residual.envs.env",
]


@pytest.mark.parametrize("name", MODULES)
def test_docstring_examples_run(name):
    module = importlib.import_module(name)
    finder = doctest.DocTestFinder(exclude_empty=True)
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    tests = [t for t in finder.find(module, name, globs=dict(vars(module))) if t.examples]
    assert tests, f"no examples in {name}"
    for test in tests:
        runner.run(test)
    result = runner.summarize(verbose=False)
    assert result.failed == 0, f"{result.failed} of {result.attempted} examples failed in {name}"
