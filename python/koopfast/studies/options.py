"""Parsing and checking a study's command-line options (shared by the studies).

Every option is checked before any work: a bad value raises :class:`StudyUsageError`, which the
command line prints as one line on stderr with exit code 2. Numbers are parsed by
:func:`integer` and :func:`number` (argparse ``type=``), lists by :func:`parse_list`; ranges are
checked by the studies' configurations with :func:`check_range`, whose message states the bound.
"""

from __future__ import annotations

import argparse
import math
import os
import re
from collections.abc import Sequence
from pathlib import Path

from . import StudyUsageError

__all__ = [
    "check_distinct",
    "check_length",
    "check_out",
    "output_folder",
    "check_range",
    "integer",
    "number",
    "parse_list",
    "show",
]

_NUM = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")
_INT = re.compile(r"^[+-]?\d+$")


def _to_number(text: str) -> float:
    s = str(text).strip()
    if not _NUM.match(s):
        raise ValueError(f"not a number: {text!r}")
    v = float(s)
    if not math.isfinite(v):
        raise ValueError(f"not a finite number: {text!r}")
    return v


def _to_integer(text: str) -> int:
    s = str(text).strip()
    if _INT.match(s):
        return int(s)  # exact, however long
    v = _to_number(s)
    if v != int(v):
        raise ValueError(f"not a whole number: {text!r}")
    return int(v)


def integer(text: str) -> int:
    """argparse ``type=``: a whole number, also written like ``2e4`` (finite)."""
    try:
        return _to_integer(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"invalid int value: {text!r} (a whole number such as 20 or 2e4)"
        ) from None


def number(text: str) -> float:
    """argparse ``type=``: a finite number (``nan`` and ``inf`` are refused)."""
    try:
        return _to_number(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"invalid float value: {text!r} (a finite number)"
        ) from None


def parse_list(text: str, kind: type, option: str) -> tuple:
    """``"2000,1e4,2e4"`` -> ``(2000, 10000, 20000)``: finite numbers, whole ones for ``kind``
    int; an empty list (``""``) is an error, not the default."""
    items = [s.strip() for s in str(text).split(",")]
    if all(not s for s in items):
        raise StudyUsageError(f"{option}: give at least one value (got {text!r})")
    conv = _to_integer if kind is int else _to_number
    try:
        return tuple(conv(s) for s in items)
    except ValueError as e:
        raise StudyUsageError(
            f"{option}: cannot parse {text!r}: {e} (a comma-separated list of finite "
            f"{'whole numbers' if kind is int else 'numbers'})"
        ) from None


def show(x) -> str:
    """A number for a message: ``1,000``, ``0.25``, ``1e+300``; integers of any size."""
    if isinstance(x, bool) or not isinstance(x, (int, float)):
        return repr(x)
    if isinstance(x, int):
        return f"{x:,}" if abs(x) < 10**30 else f"about 1e{len(str(abs(x))) - 1}"
    return f"{x:g}"


def check_range(value, name: str, low, high, kind: str = "") -> None:
    """:class:`StudyUsageError` unless ``low <= value <= high`` (and finite), worded
    ``"{name} must be [kind ]>= low and <= high, got value"``."""
    finite = isinstance(value, int) or math.isfinite(float(value))
    if not (finite and low <= value <= high):
        what = f"{kind} " if kind else ""
        raise StudyUsageError(
            f"{name} must be {what}>= {show(low)} and <= {show(high)}, got {show(value)}"
        )


def check_length(values: Sequence, option: str, high: int) -> None:
    """:class:`StudyUsageError` unless ``1 <= len(values) <= high``."""
    if not values:
        raise StudyUsageError(f"{option}: give at least one value")
    if len(values) > high:
        raise StudyUsageError(f"{option}: at most {high} values, got {len(values)}")


def check_distinct(values: Sequence, option: str) -> None:
    """:class:`StudyUsageError` if a value repeats."""
    seen = set()
    for v in values:
        if v in seen:
            raise StudyUsageError(f"{option}: the value {v!r} is given twice")
        seen.add(v)


def check_out(path) -> Path:
    """``--out`` as a path, refused when empty (``""`` would silently mean the current folder)."""
    if path is None or not str(os.fspath(path)).strip():
        raise StudyUsageError(f"--out: give an output folder, got {str(path)!r}")
    return Path(path)


def output_folder(path) -> Path:
    """The output folder of ``--out`` (:func:`check_out`), created if needed and checked
    writable."""
    from .report import ensure_writable_dir

    check_out(path)
    try:
        return ensure_writable_dir(path)
    except OSError as e:
        raise StudyUsageError(f"--out: {e}") from None
