"""Argument types of the command-line tools: a bad value ends in argparse's usage line, not a traceback.

Examples:
    >>> import argparse
    >>> parser = argparse.ArgumentParser()
    >>> _ = parser.add_argument("--episodes", type=at_least(1))
    >>> parser.parse_args(["--episodes", "3"]).episodes
    3
    >>> json_object('{"scene": {"friction": 0.7}}')
    {'scene': {'friction': 0.7}}
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable

__all__ = ["at_least", "json_object"]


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


def json_object(text: str) -> dict:
    """A JSON object (``dict``), e.g. env-config overrides."""
    try:
        value = json.loads(text)
    except json.JSONDecodeError as err:
        raise argparse.ArgumentTypeError(f"not valid JSON ({err}): {text!r}") from None
    if not isinstance(value, dict):
        raise argparse.ArgumentTypeError(f"expected a JSON object, got {text!r}")
    return value
