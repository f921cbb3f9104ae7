"""Reference paths for the robot's tracking controllers."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["SemicircleReference", "semicircle_reference"]


@dataclass(frozen=True, eq=False)
class SemicircleReference:
    """Sampled semicircle reference with its analytic feedforward.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Times [s], ``0, dt, ..., <= T/2``.
    xy : ndarray, shape (n, 2)
        Reference positions ``[sin(w t), 1 - cos(w t)]``, ``w = 2 pi / T``.
    theta : ndarray, shape (n,)
        Reference heading ``w t`` (tangent direction).
    v : ndarray, shape (n,)
        Feedforward linear speed, ``w`` (radius 1).
    omega : ndarray, shape (n,)
        Feedforward yaw rate, ``w``.
    """

    t: np.ndarray
    xy: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    omega: np.ndarray

    @property
    def poses(self) -> np.ndarray:
        """Reference poses ``(x, y, theta)``, shape (n, 3)."""
        return np.column_stack([self.xy, self.theta])

    @property
    def commands(self) -> np.ndarray:
        """Feedforward commands ``(v, omega)``, shape (n, 2)."""
        return np.column_stack([self.v, self.omega])

    def __len__(self) -> int:
        return int(self.t.size)


def semicircle_reference(T_period: float, dt: float = 0.1) -> SemicircleReference:
    """The robot study's test reference ``[sin(2 pi t / T), 1 - cos(2 pi t / T)]``, t in [0, T/2].

    It is the upper half of the unit circle centred at ``(0, 1)``, travelled
    counter-clockwise from the origin with heading 0 at ``t = 0``.

    Parameters
    ----------
    T_period : float
        Period ``T`` [s] of the full circle; the reference lasts ``T / 2``.
    dt : float, default 0.1
        Sampling period (the command hold).

    Returns
    -------
    SemicircleReference
        ``n = floor(T / (2 dt)) + 1`` samples.
    """
    if not np.isfinite(T_period) or T_period <= 0:
        raise ValueError(f"T_period must be > 0, got {T_period!r}")
    if not np.isfinite(dt) or dt <= 0 or dt > T_period / 2:
        raise ValueError(f"dt must be in (0, T_period/2], got {dt!r}")
    n = int(math.floor(0.5 * T_period / dt + 1e-9)) + 1
    t = np.arange(n) * dt
    w = 2.0 * np.pi / T_period
    xy = np.column_stack([np.sin(w * t), 1.0 - np.cos(w * t)])
    return SemicircleReference(t=t, xy=xy, theta=w * t, v=np.full(n, w), omega=np.full(n, w))
