"""Dictionaries of observables ``Psi(z)``, ``z = [x, u]``.

Every built-in dictionary starts with the constant 1 and the coordinates of ``z`` (so the
selection matrix ``B`` picks features ``1 .. nz``), followed by its own features; it is built in
Rust once ``nz`` is known. These objects hold only hyperparameters, so models pickle.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from . import _core


def _count(value, name: str, minimum: int) -> int:
    """An integer hyperparameter >= minimum, or a KoopfastError naming it."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise _core.KoopfastError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class Dictionary:
    """Base class: ``build(nz)`` returns the feature map used by the Rust core."""

    def build(self, nz: int) -> _core.Dictionary:
        raise NotImplementedError

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"

    def get_params(self) -> dict:
        return dict(vars(self))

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


class Trigonometric(Dictionary):
    """``[1, z, sin z_a, cos z_a (a in angles), sin z_a z_i, cos z_a z_i (i in multipliers)]``.

    For a unicycle ``z = [x, y, theta, v, omega]``:
    ``Trigonometric(angles=[2], multipliers=[3, 4])``.
    """

    def __init__(self, angles: Sequence[int] = (0,), multipliers: Sequence[int] = ()):
        self.angles = tuple(angles)
        self.multipliers = tuple(multipliers)

    def build(self, nz: int) -> _core.Dictionary:
        angles = [_count(a, "an angle index", 0) for a in self.angles]
        multipliers = [_count(i, "a multiplier index", 0) for i in self.multipliers]
        return _core.Dictionary.trigonometric(nz, angles, multipliers)


class RadialBasis(Dictionary):
    """``[1, z, phi(||z - c_k||)]`` on ``centers`` (n_centers, nz).

    ``kind="thin_plate"``: ``r^2 ln r``; ``kind="gaussian"``: ``exp(-(epsilon r)^2)``.
    """

    def __init__(self, centers, kind: str = "thin_plate", epsilon: float = 1.0):
        self.centers = np.asarray(centers, dtype=np.float64)
        self.kind = kind
        self.epsilon = float(epsilon)

    def get_params(self) -> dict:
        return {"centers": self.centers.tolist(), "kind": self.kind, "epsilon": self.epsilon}

    def build(self, nz: int) -> _core.Dictionary:
        c = np.ascontiguousarray(np.atleast_2d(self.centers))
        if c.shape[1] != nz:
            raise _core.ShapeError(f"centers must be (n_centers, {nz}), got shape {c.shape}")
        return _core.Dictionary.radial_basis(c, self.kind, self.epsilon)


class Concat(Dictionary):
    """``[1, z]`` once, then the extra features of each part in turn."""

    def __init__(self, *parts: Dictionary):
        if not parts:
            raise _core.KoopfastError("Concat needs at least one dictionary")
        for p in parts:
            if not isinstance(p, Dictionary) or isinstance(p, CustomDictionary):
                raise _core.KoopfastError(f"Concat takes built-in dictionaries, got {p!r}")
        self.parts = tuple(parts)

    def get_params(self) -> dict:
        return {"parts": self.parts}

    def build(self, nz: int) -> _core.Dictionary:
        return _core.Dictionary.concat([p.build(nz) for p in self.parts])


class CustomDictionary(Dictionary):
    """A user dictionary in Python (slower: evaluated in numpy, then handed to the core).

    ``func(Z)`` maps ``Z`` (T, nz) to ``(Psi (T, Q), J (T, Q, nz))``; ``hessian(Z)`` optionally
    gives ``(T, Q, nz, nz)`` (needed for ``order=2`` sensitivities). ``selection`` lists, for each
    coordinate of ``z``, the feature equal to it (default ``1 .. nz``).
    """

    def __init__(self, func: Callable, hessian: Callable | None = None, selection=None):
        self.func = func
        self.hessian = hessian
        self.selection = None if selection is None else tuple(int(s) for s in selection)

    def evaluate(self, Z: np.ndarray, *, jacobian: bool = True, hessian: bool = False) -> dict:
        Z = np.ascontiguousarray(Z, dtype=np.float64)
        psi, jac = self.func(Z)
        psi = np.ascontiguousarray(psi, dtype=np.float64)
        jac = np.ascontiguousarray(jac, dtype=np.float64)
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
        out = {"values": psi, "jacobian": jac}
        if hessian:
            if self.hessian is None:
                raise _core.KoopfastError("this CustomDictionary has no hessian function")
            h = np.ascontiguousarray(self.hessian(Z), dtype=np.float64)
            if h.shape != (t, q, nz, nz):
                raise _core.ShapeError(f"hessian must return ({t}, {q}, {nz}, {nz}), got {h.shape}")
            out["hessian"] = h
        for k, v in out.items():
            if not np.all(np.isfinite(v)):
                raise _core.NonFiniteError(f"the user dictionary returned NaN or infinite {k}")
        return out

    def features(self, xs, us) -> _core.PrecomputedFeatures:
        """Evaluates on every trajectory and wraps the result for the core."""
        vals, jacs, hess = [], [], [] if self.hessian is not None else None
        for x, u in zip(xs, us, strict=False):
            e = self.evaluate(np.hstack([x, u]), hessian=self.hessian is not None)
            vals.append(e["values"])
            jacs.append(e["jacobian"])
            if hess is not None:
                hess.append(e["hessian"])
        nz = xs[0].shape[1] + us[0].shape[1]
        sel = list(self.selection) if self.selection is not None else list(range(1, nz + 1))
        return _core.PrecomputedFeatures(sel, vals, jacs, hess)

    def build(self, nz: int):
        return self
