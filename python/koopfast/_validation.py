"""Array coercion and validation at the Python boundary (shapes, dtypes, NaN)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ._core import KoopfastError, NonFiniteError, ShapeError

#: dtype kinds of real numbers: bool, signed and unsigned integers, floats (``O``: Python objects,
#: converted one by one).
_REAL_KINDS = "biuf"


def as_real_array(a, name: str) -> np.ndarray:
    """``a`` as a float64 array, or a ``TypeError`` naming ``name`` when it is not an array of real
    numbers: complex numbers (whose imaginary part numpy would drop), strings, dates, ragged
    nesting and other objects are refused instead of converted."""
    if isinstance(a, np.ndarray) and a.dtype == np.float64:
        return a
    try:
        arr = np.asarray(a)
        kind = arr.dtype.kind
        if kind in _REAL_KINDS or kind == "O":
            return arr.astype(np.float64, copy=False)
    except (TypeError, ValueError) as e:
        raise TypeError(
            f"{name} must be an array of real numbers, got {_describe(a)}: {e}"
        ) from None
    raise TypeError(f"{name} must be an array of real numbers, got {_describe(a)}")


def _describe(a) -> str:
    dtype = getattr(a, "dtype", None)
    return f"{type(a).__name__} of dtype {dtype}" if dtype is not None else type(a).__name__


def as_matrix(a, name: str, *, ncols: int | None = None) -> np.ndarray:
    """A C-contiguous float64 2-D array; a 1-D array becomes one column when ``ncols`` is 1."""
    arr = as_real_array(a, name)
    if arr.ndim == 1 and ncols == 1:
        arr = arr[:, None]
    if arr.ndim != 2:
        raise ShapeError(f"{name} must be a 2-D array (snapshots as rows), got shape {arr.shape}")
    if ncols is not None and arr.shape[1] != ncols:
        raise ShapeError(f"{name} must have {ncols} columns, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise NonFiniteError(f"{name} has NaN or infinite values")
    # Aligned as well as contiguous: arrays from pickles or shared memory may be unaligned.
    return np.require(arr, requirements=["C_CONTIGUOUS", "ALIGNED"])


def _is_list(a) -> bool:
    if not isinstance(a, Sequence) or isinstance(a, (str, bytes)):
        return False
    try:
        return len(a) == 0 or np.ndim(a[0]) == 2
    except ValueError:  # ragged nesting: not a list of arrays (as_matrix names the argument)
        return False


def trajectories(X, U) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """``X`` (T, nx) and ``U`` (T, nu), or lists of them (one per trajectory).

    ``U`` may be None (an autonomous system, nu = 0). Returns lists of C-contiguous float64 arrays.
    """
    xs = list(X) if _is_list(X) else [X]
    if U is None:
        us = [None] * len(xs)
    else:
        us = list(U) if _is_list(U) else [U]
    if len(xs) == 0:
        raise ShapeError("no trajectory given")
    if len(us) != len(xs):
        raise ShapeError(f"{len(xs)} state trajectories but {len(us)} input trajectories")
    xs = [as_matrix(x, f"X[{k}]" if len(xs) > 1 else "X") for k, x in enumerate(xs)]
    nx = xs[0].shape[1]
    out_u: list[np.ndarray] = []
    for k, (x, u) in enumerate(zip(xs, us, strict=False)):
        name = f"[{k}]" if len(xs) > 1 else ""
        if x.shape[1] != nx:
            raise ShapeError(f"X{name} has {x.shape[1]} states, X[0] has {nx}")
        u = np.zeros((x.shape[0], 0)) if u is None else as_real_array(u, f"U{name}")
        u = as_matrix(u, f"U{name}", ncols=1 if u.ndim == 1 else None)
        if u.shape[0] != x.shape[0]:
            raise ShapeError(
                f"X{name} has {x.shape[0]} snapshots but U{name} has {u.shape[0]}: "
                "give one input row per state row"
            )
        if out_u and u.shape[1] != out_u[0].shape[1]:
            raise ShapeError(f"U{name} has {u.shape[1]} inputs, U[0] has {out_u[0].shape[1]}")
        out_u.append(u)
    return xs, out_u


def real(value) -> float:
    """``float(value)`` of a real number, infinite for an integer beyond the float range (where
    ``float`` and ``np.isfinite`` raise ``OverflowError`` / ``TypeError``)."""
    try:
        return float(value)
    except OverflowError:
        return float("inf") if value > 0 else float("-inf")


def real_number(value, name: str) -> float:
    """A real number as a float (infinite for an integer beyond the float range), or a
    ``TypeError`` naming it; its range is the core's to check."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    return real(value)


def check_fraction(value, name: str, *, positive: bool = False) -> float:
    """A finite real number ``>= 0`` (``> 0`` with ``positive``), or an error naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a real number, got {value!r}")
    v = real(value)
    if not np.isfinite(v) or v < 0 or (positive and v == 0):
        bound = "> 0" if positive else ">= 0"
        raise KoopfastError(f"{name} must be a finite number {bound}, got {value!r}")
    return v


def check_count(value, name: str, minimum: int = 0, maximum: int = 2**63 - 1) -> int:
    """An integer in ``[minimum, maximum]`` (no bool, no float), or an error naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if not minimum <= value <= maximum:
        kind = {0: "a nonnegative integer", 1: "a positive integer"}.get(
            minimum, f"an integer >= {minimum}"
        )
        raise KoopfastError(f"{name} must be {kind} (at most {maximum}), got {value!r}")
    return int(value)


def check_flag(value, name: str) -> bool:
    """A boolean option (``True``/``False``, numpy's too), or a ``TypeError`` naming it: a string
    such as ``"no"`` would otherwise count as true."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise TypeError(f"{name} must be True or False, got {value!r}")
