"""Dictionaries of observables ``Psi(z)``, ``z = [x, u]``.

Every built-in dictionary starts with the constant 1 and the coordinates of ``z`` (so the
selection matrix ``B`` picks features ``1 .. nz``), followed by its own features; it is built in
Rust once ``nz`` is known. These objects hold only hyperparameters (stored unchanged, as
scikit-learn expects), so models pickle and ``clone`` / ``GridSearchCV`` work on them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from itertools import combinations_with_replacement
from typing import NamedTuple

import numpy as np

from . import _core
from ._params import Params
from ._validation import as_real_array, real


def _count(value, name: str, minimum: int) -> int:
    """An integer hyperparameter >= minimum, or a KoopfastError naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise _core.KoopfastError(f"{name} must be an integer >= {minimum}, got {value!r}")
    if value > 2**31:
        raise _core.KoopfastError(f"{name} must be an integer <= 2**31, got {value!r}")
    return int(value)


def _indices(values, name: str, nz: int) -> list[int]:
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
        raise TypeError(f"{name} must be a sequence of coordinate indices, got {values!r}")
    out = [_count(v, f"{name}[{k}]", 0) for k, v in enumerate(values)]
    for k, v in enumerate(out):
        if v >= nz:
            raise _core.KoopfastError(f"{name}[{k}] = {v} is out of range for nz = {nz}")
        if v in out[:k]:
            raise _core.KoopfastError(f"{name} contains {v} twice")
    return out


def coordinate_names(nx: int, nu: int) -> list[str]:
    """``["x0", ..., "u0", ...]``: the default names of the coordinates of ``z``."""
    return [f"x{i}" for i in range(nx)] + [f"u{i}" for i in range(nu)]


class Dictionary(Params):
    """Base class: ``build(nz)`` returns the feature map used by the Rust core."""

    def build(self, nz: int) -> _core.Dictionary:
        raise NotImplementedError

    def feature_names(self, names: Sequence[str]) -> list[str]:
        """Names of the features for coordinates named ``names`` (len nz)."""
        return ["1", *names, *self._extra_names(list(names))]

    def _extra_names(self, names: list[str]) -> list[str]:
        raise NotImplementedError

    def __eq__(self, other) -> bool:
        return type(self) is type(other) and repr(self) == repr(other)

    def __hash__(self) -> int:
        return hash(repr(self))


class Polynomial(Dictionary):
    """All monomials of ``z`` up to total ``degree`` (constant included), ``Q = C(nz + d, d)``.

    Order: by degree, then as ``itertools.combinations_with_replacement(range(nz), d)``.
    """

    def __init__(self, degree: int = 3):
        self.degree = degree

    def build(self, nz: int) -> _core.Dictionary:
        return _core.Dictionary.polynomial(nz, _count(self.degree, "degree", 1))

    def _extra_names(self, names: list[str]) -> list[str]:
        out = []
        for d in range(2, _count(self.degree, "degree", 1) + 1):
            for combo in combinations_with_replacement(range(len(names)), d):
                out.append(" ".join(names[i] for i in combo))
        return out


class Trigonometric(Dictionary):
    """``[1, z, sin z_a, cos z_a (a in angles), sin z_a z_i, cos z_a z_i (i in multipliers)]``.

    For a unicycle ``z = [x, y, theta, v, omega]``:
    ``Trigonometric(angles=[2], multipliers=[3, 4])``.
    """

    def __init__(self, angles: Sequence[int] = (0,), multipliers: Sequence[int] = ()):
        self.angles = angles
        self.multipliers = multipliers

    def build(self, nz: int) -> _core.Dictionary:
        angles = _indices(self.angles, "angles", nz)
        multipliers = _indices(self.multipliers, "multipliers", nz)
        return _core.Dictionary.trigonometric(nz, angles, multipliers)

    def _extra_names(self, names: list[str]) -> list[str]:
        out = []
        for a in self.angles:
            out += [f"sin({names[a]})", f"cos({names[a]})"]
        for a in self.angles:
            for i in self.multipliers:
                out += [f"sin({names[a]}) {names[i]}", f"cos({names[a]}) {names[i]}"]
        return out


class RadialBasis(Dictionary):
    """``[1, z, phi(||z - c_k||)]`` on ``centers`` (n_centers, nz).

    ``kind="thin_plate"``: ``r^2 ln r``; ``kind="gaussian"``: ``exp(-(epsilon r)^2)``.
    """

    def __init__(self, centers, kind: str = "thin_plate", epsilon: float = 1.0):
        self.centers = centers
        self.kind = kind
        self.epsilon = epsilon

    def build(self, nz: int) -> _core.Dictionary:
        c = np.array(as_real_array(self.centers, "centers"), copy=True, ndmin=2, order="C")
        if c.ndim != 2 or c.shape[1] != nz:
            raise _core.ShapeError(f"centers must be (n_centers, {nz}), got shape {c.shape}")
        if not isinstance(self.kind, str):
            raise TypeError(f"kind must be 'thin_plate' or 'gaussian', got {self.kind!r}")
        if self.kind not in ("thin_plate", "gaussian"):
            raise _core.KoopfastError(
                f"unknown RBF kind {self.kind!r}: use 'thin_plate' or 'gaussian'"
            )
        eps = self.epsilon
        if isinstance(eps, bool) or not isinstance(eps, (int, float, np.integer, np.floating)):
            raise TypeError(f"epsilon must be a real number, got {eps!r}")
        return _core.Dictionary.radial_basis(c, self.kind, real(eps))

    def _extra_names(self, names: list[str]) -> list[str]:
        n = np.atleast_2d(np.asarray(self.centers)).shape[0]
        return [f"rbf{k}" for k in range(n)]


class Concat(Dictionary):
    """``[1, z]`` once, then the extra features of each part in turn.

    ``Concat(Polynomial(2), Trigonometric([1]))`` or ``Concat(parts=[...])``.
    """

    def __init__(self, *args: Dictionary, parts: Sequence[Dictionary] | None = None):
        if args and parts is not None:
            raise TypeError("give the parts as arguments or as parts=..., not both")
        self.parts = args if parts is None else parts

    def build(self, nz: int) -> _core.Dictionary:
        if not self.parts:
            raise _core.KoopfastError("Concat needs at least one dictionary")
        for p in self.parts:
            if not isinstance(p, Dictionary) or isinstance(p, CustomDictionary):
                raise _core.KoopfastError(f"Concat takes built-in dictionaries, got {p!r}")
        return _core.Dictionary.concat([p.build(nz) for p in self.parts])

    def _extra_names(self, names: list[str]) -> list[str]:
        return [n for p in self.parts for n in p._extra_names(names)]

    def __repr__(self) -> str:
        return f"Concat({', '.join(repr(p) for p in self.parts)})"


class Evaluation(NamedTuple):
    """Features at T points: values (T, Q), jacobian (T, Q, nz) and hessian (T, Q, nz, nz)."""

    values: np.ndarray
    jacobian: np.ndarray | None
    hessian: np.ndarray | None


class CustomDictionary(Dictionary):
    """A user dictionary in Python (slower: evaluated in numpy, then handed to the core).

    ``func(Z)`` maps ``Z`` (T, nz) to ``(Psi (T, Q), J (T, Q, nz))``; ``hessian(Z)`` optionally
    gives ``(T, Q, nz, nz)`` (needed for the second-order sensitivity). ``selection`` lists, for
    each coordinate of ``z``, the feature equal to it (default ``1 .. nz``).
    """

    def __init__(self, func: Callable, hessian: Callable | None = None, selection=None):
        self.func = func
        self.hessian = hessian
        self.selection = selection

    def _selection(self, nz: int) -> list[int]:
        if self.selection is None:
            return list(range(1, nz + 1))
        return [_count(s, f"selection[{k}]", 0) for k, s in enumerate(self.selection)]

    def evaluate(self, Z: np.ndarray, jacobian: bool = True, hessian: bool = False) -> Evaluation:
        Z = np.ascontiguousarray(Z, dtype=np.float64)
        out = self.func(Z)
        if not (isinstance(out, tuple) and len(out) == 2):
            raise TypeError(
                "a CustomDictionary's func(Z) must return a tuple (Psi (T, Q), J (T, Q, nz)), "
                f"got {type(out).__name__}"
            )
        # Complex or non-numeric features are refused (numpy would drop an imaginary part).
        psi = np.ascontiguousarray(as_real_array(out[0], "the dictionary's Psi"))
        jac = np.ascontiguousarray(as_real_array(out[1], "the dictionary's J"))
        t, nz = Z.shape
        if psi.ndim != 2 or psi.shape[0] != t:
            raise _core.ShapeError(
                f"the dictionary must return Psi of shape ({t}, Q), got {psi.shape}"
            )
        q = psi.shape[1]
        if jac.shape != (t, q, nz):
            raise _core.ShapeError(
                f"the dictionary must return J of shape ({t}, {q}, {nz}), got {jac.shape}"
            )
        h = None
        if hessian:
            if self.hessian is None:
                raise _core.KoopfastError("this CustomDictionary has no hessian function")
            h = np.ascontiguousarray(as_real_array(self.hessian(Z), "the dictionary's hessian"))
            if h.shape != (t, q, nz, nz):
                raise _core.ShapeError(f"hessian must return ({t}, {q}, {nz}, {nz}), got {h.shape}")
        for name, v in (("values", psi), ("jacobian", jac), ("hessian", h)):
            if v is not None and not np.all(np.isfinite(v)):
                raise _core.NonFiniteError(f"the user dictionary returned NaN or infinite {name}")
        return Evaluation(psi, jac if jacobian else None, h)

    def features(self, xs, us) -> _core.PrecomputedFeatures:
        """Evaluates on every trajectory and wraps the result for the core."""
        vals: list[np.ndarray] = []
        jacs: list[np.ndarray] = []
        hess: list[np.ndarray] | None = [] if self.hessian is not None else None
        nx, nu = xs[0].shape[1], us[0].shape[1]
        for x, u in zip(xs, us, strict=True):
            z, _ = _core.stack_points(x, u, nx, nu)
            e = self.evaluate(z, hessian=hess is not None)
            vals.append(e.values)
            jacs.append(e.jacobian)  # type: ignore[arg-type]  # asked for: not None
            if hess is not None:
                hess.append(e.hessian)  # type: ignore[arg-type]
        nz = xs[0].shape[1] + us[0].shape[1]
        return _core.PrecomputedFeatures(self._selection(nz), vals, jacs, hess)

    def build(self, nz: int):
        return self

    def _extra_names(self, names: list[str]) -> list[str]:
        raise _core.KoopfastError("a CustomDictionary has no feature names")
