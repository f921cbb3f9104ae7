"""Parsing and checking a study's command-line options (shared by the studies)."""

from __future__ import annotations

import re

from . import StudyUsageError

__all__ = ["parse_list"]

_NUM = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


def parse_list(text: str, kind: type, option: str) -> tuple:
    """``"2000,1e4,2e4"`` -> ``(2000, 10000, 20000)`` (``kind`` int: must be whole numbers)."""
    items = [s.strip() for s in str(text).split(",")]
    if not items or any(not _NUM.match(s) for s in items):
        raise StudyUsageError(
            f"{option}: cannot parse {text!r} as a comma-separated list of numbers"
        )
    vals = [float(s) for s in items]
    if kind is int:
        if any(v != int(v) for v in vals):
            raise StudyUsageError(f"{option}: values must be whole numbers, got {text!r}")
        return tuple(int(v) for v in vals)
    return tuple(vals)
