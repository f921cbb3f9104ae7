"""Tracking laws designed on the ideal unicycle: the lower layer of the robot's hierarchical
controller (paper Fig. 1), giving the nominal command ``u_o``."""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from ..systems.rosbot import _as_pose, wrap_angle
from .reference import Reference

__all__ = ["kanayama", "NominalController"]


def kanayama(
    pose: ArrayLike,
    ref_pose: ArrayLike,
    v_ref: float,
    omega_ref: float,
    kx: float = 2.0,
    ky: float = 9.0,
    ktheta: float = 6.0,
) -> tuple[float, float]:
    """Kanayama et al. (1990) tracking law for the ideal unicycle.

    With the error expressed in the robot frame,
    ``e = R(-theta) (p_ref - p)`` and ``e_theta = wrap(theta_ref - theta)``::

        v     = v_ref cos(e_theta) + kx e_x
        omega = omega_ref + v_ref (ky e_y + ktheta sin(e_theta))

    Parameters
    ----------
    pose : array_like, shape (3,)
        Current ``(x, y, theta)``.
    ref_pose : array_like, shape (3,)
        Reference ``(x_r, y_r, theta_r)``.
    v_ref, omega_ref : float
        Reference (feedforward) speeds.
    kx : float, default 2.0
        Along-track gain [1/s].
    ky : float, default 9.0
        Cross-track gain [1/m^2].
    ktheta : float, default 6.0
        Heading gain [1/m]; the default ``2 sqrt(ky)`` critically damps the
        linearized cross-track error (natural frequency ``v_ref sqrt(ky)``), slow
        enough for a 0.1 s command hold at the study's speeds.

    Returns
    -------
    v, omega : float
        Commands for the ideal unicycle (no saturation applied).
    """
    p = _as_pose(pose)
    r = _as_pose(ref_pose)
    dx, dy = r[0] - p[0], r[1] - p[1]
    c, s = math.cos(p[2]), math.sin(p[2])
    ex = c * dx + s * dy
    ey = -s * dx + c * dy
    eth = float(wrap_angle(r[2] - p[2]))
    v = v_ref * math.cos(eth) + kx * ex
    omega = omega_ref + v_ref * (ky * ey + ktheta * math.sin(eth))
    return float(v), float(omega)


class NominalController:
    """The Kanayama law alone: ``u_o = kanayama(pose, r_k, v_ref,k, omega_ref,k)``.

    Parameters
    ----------
    kx, ky, ktheta : float
        Gains of :func:`kanayama`.
    name : str, default "Kanayama"
        Label in reports.
    """

    def __init__(
        self, kx: float = 2.0, ky: float = 9.0, ktheta: float = 6.0, name: str = "Kanayama"
    ):
        self.kx, self.ky, self.ktheta = float(kx), float(ky), float(ktheta)
        self.name = name

    def nominal(self, k: int, pose: np.ndarray, reference: Reference) -> np.ndarray:
        """``u_o`` (2,) at step ``k`` for ``pose`` (3,) on ``reference`` (sampled every hold)."""
        k = reference.step_index(k)
        r = (reference.xy[k, 0], reference.xy[k, 1], reference.theta[k])
        v, w = kanayama(pose, r, reference.v[k], reference.omega[k], self.kx, self.ky, self.ktheta)
        return np.array([v, w])

    def step(self, k: int, pose: np.ndarray, reference: Reference) -> np.ndarray:
        """The command (2,) to hold over ``[t_k, t_k+1)``; records ``last_nominal``."""
        self.last_nominal = self.nominal(k, pose, reference)
        self.last_target = None
        return self.last_nominal
