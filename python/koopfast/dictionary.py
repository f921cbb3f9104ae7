"""Dictionaries of observables ``Psi(z)``, ``z = [x, u]``.

Every built-in dictionary starts with the constant 1 and the coordinates of ``z`` (so the
selection matrix ``B`` picks features ``1 .. nz``), followed by its own features; it is built in
Rust once ``nz`` is known. These objects hold only hyperparameters (stored unchanged, as
scikit-learn expects), so models pickle and ``clone`` / ``GridSearchCV`` work on them.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import numpy as np

from . import _core
from ._params import Params
from ._validation import as_real_array, real


def _integer(value, name: str) -> int:
    """An integer hyperparameter (type coercion only: the core checks its range)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {value!r}")
    return int(value)


def _count(value, name: str, minimum: int) -> int:
    """An integer >= minimum, or a KoopfastError naming it (for values the core takes as given,
    like a custom dictionary's selection)."""
    value = _integer(value, name)
    if value < minimum:
        raise _core.KoopfastError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return value


def _indices(values, name: str) -> list[int]:
    if isinstance(values, (str, bytes)) or not isinstance(values, Sequence):
        raise TypeError(f"{name} must be a sequence of coordinate indices, got {values!r}")
    return [_integer(v, f"{name}[{k}]") for k, v in enumerate(values)]


def coordinate_names(nx: int, nu: int) -> list[str]:
    """``["x0", ..., "u0", ...]``: the default names of the coordinates of ``z``."""
    return [f"x{i}" for i in range(nx)] + [f"u{i}" for i in range(nu)]


class Dictionary(Params):
    """Base class: ``build(nz)`` returns the feature map used by the Rust core."""

    def build(self, nz: int) -> _core.DictionaryCore:
        raise NotImplementedError

    def feature_names(self, names: Sequence[str]) -> list[str]:
        """Names of the features for coordinates named ``names`` (len nz), from the core."""
        names = [str(n) for n in names]
        return self.build(len(names)).feature_names(names)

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

    def build(self, nz: int) -> _core.DictionaryCore:
        degree = _integer(self.degree, "degree")
        return _core.DictionaryCore.from_spec("polynomial", {"nz": nz, "degree": degree})


class Trigonometric(Dictionary):
    """``[1, z, sin z_a, cos z_a (a in angles), sin z_a z_i, cos z_a z_i (i in multipliers)]``.

    For a unicycle ``z = [x, y, theta, v, omega]``:
    ``Trigonometric(angles=[2], multipliers=[3, 4])``.
    """

    def __init__(self, angles: Sequence[int] = (0,), multipliers: Sequence[int] = ()):
        self.angles = angles
        self.multipliers = multipliers

    def build(self, nz: int) -> _core.DictionaryCore:
        angles = _indices(self.angles, "angles")
        multipliers = _indices(self.multipliers, "multipliers")
        params = {"nz": nz, "angles": angles, "multipliers": multipliers}
        return _core.DictionaryCore.from_spec("trigonometric", params)


class RadialBasis(Dictionary):
    """``[1, z, phi(||z - c_k||)]`` on ``centers`` (n_centers, nz).

    ``kind="thin_plate"``: ``r^2 ln r``; ``kind="gaussian"``: ``exp(-(epsilon r)^2)``.
    """

    def __init__(self, centers, kind: str = "thin_plate", epsilon: float = 1.0):
        self.centers = centers
        self.kind = kind
        self.epsilon = epsilon

    def build(self, nz: int) -> _core.DictionaryCore:
        c = np.array(as_real_array(self.centers, "centers"), copy=True, ndmin=2, order="C")
        if c.ndim != 2 or c.shape[1] != nz:
            raise _core.ShapeError(f"centers must be (n_centers, {nz}), got shape {c.shape}")
        if not isinstance(self.kind, str):
            raise TypeError(f"kind must be 'thin_plate' or 'gaussian', got {self.kind!r}")
        eps = self.epsilon
        if isinstance(eps, bool) or not isinstance(eps, (int, float, np.integer, np.floating)):
            raise TypeError(f"epsilon must be a real number, got {eps!r}")
        params = {"centers": c, "kind": self.kind, "epsilon": real(eps)}
        return _core.DictionaryCore.from_spec("radial_basis", params)


class Concat(Dictionary):
    """``[1, z]`` once, then the extra features of each part in turn.

    ``Concat(Polynomial(2), Trigonometric([1]))`` or ``Concat(parts=[...])``.
    """

    def __init__(self, *args: Dictionary, parts: Sequence[Dictionary] | None = None):
        if args and parts is not None:
            raise TypeError("give the parts as arguments or as parts=..., not both")
        self.parts = args if parts is None else parts

    def build(self, nz: int) -> _core.DictionaryCore:
        for p in self.parts:
            if not isinstance(p, Dictionary) or isinstance(p, CustomDictionary):
                raise _core.KoopfastError(f"Concat takes built-in dictionaries, got {p!r}")
        return _core.DictionaryCore.from_spec(
            "concat", {"parts": [p.build(nz).spec for p in self.parts]}
        )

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

    def feature_names(self, names: Sequence[str]) -> list[str]:
        raise _core.KoopfastError("a CustomDictionary has no feature names")
