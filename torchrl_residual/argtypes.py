"""Argument types of the command-line tools: a bad value ends in argparse's usage line, not a traceback.

Examples:
    >>> import argparse
    >>> parser = argparse.ArgumentParser()
    >>> _ = parser.add_argument("--episodes", type=at_least(1))
    >>> parser.parse_args(["--episodes", "3"]).episodes
    3
    >>> json_object('{"scene": {"friction": 0.7}}')
    {'scene': {'friction': 0.7}}
    >>> positive_float("1e-3"), in_unit_interval("0.3")
    (0.001, 0.3)
"""

from __future__ import annotations

import argparse
import json
import math
import os
from collections.abc import Callable

__all__ = ["at_least", "positive_float", "in_unit_interval", "existing_file", "json_object"]


def at_least(low: int) -> Callable[[str], int]:
    """An ``int`` type that refuses values below ``low``."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if value < low:
            raise argparse.ArgumentTypeError(f"expected >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


def _float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite ``float > 0``."""
    value = _float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected > 0, got {value:g}")
    return value


def in_unit_interval(text: str) -> float:
    """A ``float`` in ``(0, 1]`` (e.g. a fraction of the residual range)."""
    value = _float(text)
    if not 0 < value <= 1:
        raise argparse.ArgumentTypeError(f"expected a number in (0, 1], got {value:g}")
    return value


def existing_file(text: str) -> str:
    """The path of a file that exists."""
    if not os.path.isfile(text):
        raise argparse.ArgumentTypeError(f"no such file: {text!r}")
    return text


def json_object(text: str) -> dict:
    """A JSON object (``dict``), e.g. env-config overrides."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not valid JSON ({err}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value
