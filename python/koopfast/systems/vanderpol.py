"""Forced Van der Pol oscillator of the paper's Sec. VI-A (after Korda & Mezic 2018).

Continuous-time dynamics, state ``x = (x1, x2)`` and scalar input ``u``::

    x1' = 2 x2
    x2' = -0.8 x1 + 2 x2 - 10 x1^2 x2 + u

discretized with one classic fourth-order Runge-Kutta step per sampling period
``dt`` (0.01 s in the paper), the input being held constant over the step
(zero-order hold).

Conventions follow the rest of koopfast: snapshots are rows, a trajectory is an
array ``X`` of shape ``(T + 1, 2)`` and its inputs ``U`` have shape ``(T, 1)``
(or ``(T + 1, 1)`` when a filler input is appended so that ``z_t = [x_t, u_t]``
is defined at every snapshot).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike

from ..noise import as_rng as _as_rng

__all__ = ["VanderPol", "collect_vanderpol"]


@dataclass(frozen=True)
class VanderPol:
    """Forced Van der Pol oscillator with an RK4 discretization.

    Parameters
    ----------
    dt : float, default 0.01
        Sampling period in seconds; one RK4 step of length ``dt`` per sample.

    Attributes
    ----------
    nx : int
        Number of states (2).
    nu : int
        Number of inputs (1).

    Examples
    --------
    >>> import numpy as np
    >>> sys = VanderPol(dt=0.01)
    >>> X = sys.simulate([0.5, 0.0], np.zeros((100, 1)))
    >>> X.shape
    (101, 2)
    """

    dt: float = 0.01
    nx: ClassVar[int] = 2
    nu: ClassVar[int] = 1

    def __post_init__(self) -> None:
        if not np.isfinite(self.dt) or self.dt <= 0:
            raise ValueError(f"dt must be a positive finite number, got {self.dt!r}")

    @staticmethod
    def _check(x: ArrayLike, u: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        x = np.asarray(x, dtype=float)
        u = np.asarray(u, dtype=float)
        if x.ndim == 0 or x.shape[-1] != 2:
            raise ValueError(f"x must have shape (..., 2), got {x.shape}")
        if u.ndim == 0:
            u = u.reshape(1)
        if u.shape[-1] != 1:
            raise ValueError(f"u must have shape (..., 1), got {u.shape}")
        return x, u

    def f(self, x: ArrayLike, u: ArrayLike) -> np.ndarray:
        """Continuous-time vector field.

        Parameters
        ----------
        x : array_like, shape (..., 2)
            States (any batch shape).
        u : array_like, shape (..., 1)
            Inputs, broadcast against the batch shape of ``x``.

        Returns
        -------
        ndarray, shape (..., 2)
            Time derivative ``dx/dt``.
        """
        x, u = self._check(x, u)
        x1 = x[..., 0]
        x2 = x[..., 1]
        dx1 = 2.0 * x2
        dx2 = -0.8 * x1 + 2.0 * x2 - 10.0 * x1 * x1 * x2 + u[..., 0]
        dx1, dx2 = np.broadcast_arrays(dx1, dx2)
        return np.stack([dx1, dx2], axis=-1)

    def step(self, x: ArrayLike, u: ArrayLike) -> np.ndarray:
        """One classic RK4 step of length ``dt`` with ``u`` held over the step.

        Parameters
        ----------
        x : array_like, shape (..., 2)
            Current states.
        u : array_like, shape (..., 1)
            Inputs held constant over the step.

        Returns
        -------
        ndarray, shape (..., 2)
            States one sampling period later.
        """
        x, u = self._check(x, u)
        h = self.dt
        k1 = self.f(x, u)
        k2 = self.f(x + 0.5 * h * k1, u)
        k3 = self.f(x + 0.5 * h * k2, u)
        k4 = self.f(x + h * k3, u)
        return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def simulate(self, x0: ArrayLike, U: ArrayLike) -> np.ndarray:
        """Simulate the discretized system under an input sequence.

        Parameters
        ----------
        x0 : array_like, shape (2,) or (B, 2)
            Initial state (or a batch of ``B`` initial states).
        U : array_like, shape (T, 1) or (T, B, 1)
            Inputs; ``U[t]`` is held over ``[t dt, (t + 1) dt)``. A 1-D array of
            shape ``(T,)`` is accepted for a single trajectory.

        Returns
        -------
        X : ndarray, shape (T + 1, 2) or (T + 1, B, 2)
            ``X[0] = x0`` and ``X[t + 1] = step(X[t], U[t])``.
        """
        x0 = np.asarray(x0, dtype=float)
        U = np.asarray(U, dtype=float)
        if x0.ndim == 1:
            if x0.shape != (2,):
                raise ValueError(f"x0 must have shape (2,), got {x0.shape}")
            if U.ndim == 1:
                U = U[:, None]
            if U.ndim != 2 or U.shape[1] != 1:
                raise ValueError(f"U must have shape (T, 1), got {U.shape}")
            return self._simulate_single(x0, U[:, 0])
        if x0.ndim != 2 or x0.shape[1] != 2:
            raise ValueError(f"x0 must have shape (2,) or (B, 2), got {x0.shape}")
        if U.ndim != 3 or U.shape[1:] != (x0.shape[0], 1):
            raise ValueError(f"U must have shape (T, {x0.shape[0]}, 1), got {U.shape}")
        X = np.empty((U.shape[0] + 1, *x0.shape))
        X[0] = x0
        for t in range(U.shape[0]):
            X[t + 1] = self.step(X[t], U[t])
        return X

    def _simulate_single(self, x0: np.ndarray, u: np.ndarray) -> np.ndarray:
        # Scalar-float loop: same RK4 as `step`, ~10x faster than tiny numpy ops.
        h = float(self.dt)
        h2 = 0.5 * h
        h6 = h / 6.0
        X = np.empty((u.shape[0] + 1, 2))
        X[0] = x0
        a, b = float(x0[0]), float(x0[1])
        for t, ut in enumerate(u.tolist()):
            k1a = 2.0 * b
            k1b = -0.8 * a + 2.0 * b - 10.0 * a * a * b + ut
            pa, pb = a + h2 * k1a, b + h2 * k1b
            k2a = 2.0 * pb
            k2b = -0.8 * pa + 2.0 * pb - 10.0 * pa * pa * pb + ut
            pa, pb = a + h2 * k2a, b + h2 * k2b
            k3a = 2.0 * pb
            k3b = -0.8 * pa + 2.0 * pb - 10.0 * pa * pa * pb + ut
            pa, pb = a + h * k3a, b + h * k3b
            k4a = 2.0 * pb
            k4b = -0.8 * pa + 2.0 * pb - 10.0 * pa * pa * pb + ut
            a = a + h6 * (k1a + 2.0 * k2a + 2.0 * k3a + k4a)
            b = b + h6 * (k1b + 2.0 * k2b + 2.0 * k3b + k4b)
            X[t + 1, 0] = a
            X[t + 1, 1] = b
        return X


def collect_vanderpol(
    n_pairs: int,
    rng: np.random.Generator | int | None = None,
    x0_range: tuple[float, float] = (-1.0, 1.0),
    u_range: tuple[float, float] = (-1.0, 1.0),
    *,
    x0: ArrayLike | None = None,
    dt: float = 0.01,
    bound: float = 1e3,
) -> tuple[np.ndarray, np.ndarray]:
    """Collect one training trajectory of the forced Van der Pol oscillator.

    The inputs are i.i.d. ``u_t ~ U[u_range]`` per step. Unless ``x0`` is given,
    the initial state is drawn uniformly on the box ``x0_range`` in each state
    (``[-1, 1]^2`` by default, the box used by Korda & Mezic for this system); the
    oscillator's limit cycle (amplitude about 0.9 in both states when unforced,
    below about 1.2 under ``u ~ U[-1, 1]``) is attracting, so the trajectory stays
    bounded, which is checked against ``bound``.

    Parameters
    ----------
    n_pairs : int
        Number of snapshot pairs ``M`` (transitions).
    rng : numpy.random.Generator or int or None
        Random generator or seed.
    x0_range : (float, float), default (-1, 1)
        Box for the random initial state (same interval for both states).
    u_range : (float, float), default (-1, 1)
        Interval of the uniform input distribution.
    x0 : array_like, shape (2,), optional
        Explicit initial state (overrides ``x0_range``).
    dt : float, default 0.01
        Sampling period.
    bound : float, default 1e3
        A ``RuntimeError`` is raised if any state exceeds this magnitude or is
        not finite.

    Returns
    -------
    X : ndarray, shape (n_pairs + 1, 2)
        States; row ``t`` is ``x_t``.
    U : ndarray, shape (n_pairs + 1, 1)
        Inputs; row ``t`` is ``u_t`` applied between ``x_t`` and ``x_t+1``. The
        last row is a filler drawn from the same distribution (it drives no
        transition) so that ``z_t = [x_t, u_t]`` exists for every snapshot.
    """
    if int(n_pairs) != n_pairs or n_pairs < 1:
        raise ValueError(f"n_pairs must be a positive integer, got {n_pairs!r}")
    n_pairs = int(n_pairs)
    lo, hi = (float(v) for v in x0_range)
    ulo, uhi = (float(v) for v in u_range)
    if not (np.isfinite([lo, hi, ulo, uhi]).all() and hi >= lo and uhi >= ulo):
        raise ValueError(f"invalid ranges x0_range={x0_range!r}, u_range={u_range!r}")
    gen = _as_rng(rng)
    if x0 is None:
        x0_arr = gen.uniform(lo, hi, size=2)
    else:
        x0_arr = np.asarray(x0, dtype=float)
        if x0_arr.shape != (2,) or not np.isfinite(x0_arr).all():
            raise ValueError(f"x0 must be a finite array of shape (2,), got {x0!r}")
    U = gen.uniform(ulo, uhi, size=(n_pairs + 1, 1))
    X = VanderPol(dt=dt).simulate(x0_arr, U[:-1])
    if not np.isfinite(X).all() or np.abs(X).max() > bound:
        raise RuntimeError(
            f"Van der Pol trajectory left the bound {bound} (max |x| = {np.abs(X).max()}); "
            "reduce dt or the input range"
        )
    return X, U
