"""The open-loop training protocol of the robot study: how the data the Koopman model learns
from are collected.

Each trial starts at rest at a given pose (the test's start pose) and drives the plant with
random chattering commands: a command ``(v, omega) ~ U[v_range] x U[omega_range]`` is drawn and
held for ``k`` holds, ``k`` uniform on the integers ``hold_steps = (k_min, k_max)``, then the next
one, until the trial has ``n_holds`` holds (the last segment cut short).

The defaults (issue 10): 10 trials of 30 s (300 holds of 0.1 s), ``v in [0, 0.6]`` m/s,
``omega in [-1.5, 1.5]`` rad/s, each command held 3-9 holds. Short trials from the start pose keep
the training positions within a few metres of the test path, so that the noise on x and y is
large against the spread of the data, which is what makes its errors-in-variables bias matter
(it scales like the noise variance over the position variance); long trials wander off (about
14 m of spread for 10 x 10,000 holds) and the bias becomes negligible beside the random part.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .. import _core
from ..systems.rosbot import RosbotParams, collect_rosbot

__all__ = ["TrainingProtocol"]


@dataclass(frozen=True)
class TrainingProtocol:
    """Open-loop chattering trials (see the module docstring).

    Attributes
    ----------
    n_trials : int, default 10
    n_holds : int, default 300
        Holds (transitions) per trial.
    v_range : (float, float), default (0, 0.6)
        Linear speed commands [m/s].
    omega_range : (float, float), default (-1.5, 1.5)
        Yaw-rate commands [rad/s].
    hold_steps : (int, int), default (3, 9)
        Holds each command is kept for, uniform on the integers in between (both included).
    """

    n_trials: int = 10
    n_holds: int = 300
    v_range: tuple[float, float] = (0.0, 0.6)
    omega_range: tuple[float, float] = (-1.5, 1.5)
    hold_steps: tuple[int, int] = (3, 9)

    def __post_init__(self) -> None:
        for what in ("n_trials", "n_holds"):
            val = getattr(self, what)
            if int(val) != val or val < 1:
                raise _core.KoopfastError(f"{what} must be a positive integer, got {val!r}")
        lo, hi = self.hold_steps
        if int(lo) != lo or int(hi) != hi or lo < 1 or hi < lo:
            raise _core.KoopfastError(
                f"hold_steps must be integers 1 <= min <= max, got {self.hold_steps!r}"
            )
        for what in ("v_range", "omega_range"):
            r = getattr(self, what)
            if len(r) != 2 or not np.isfinite(r).all() or r[1] < r[0]:
                raise _core.KoopfastError(
                    f"{what} must be a finite (low, high) with low <= high, got {r!r}"
                )

    def collect(
        self,
        params: RosbotParams,
        start_pose: ArrayLike,
        rng: np.random.Generator | int | None = None,
    ) -> tuple[list[np.ndarray], list[np.ndarray]]:
        """Runs the trials on the plant ``params`` from ``start_pose`` (3,).

        Returns
        -------
        X : list of ``n_trials`` arrays (n_holds + 1, 3)
            Clean poses (theta unwrapped).
        U : list of ``n_trials`` arrays (n_holds + 1, 2)
            Commands; row ``t`` drives ``X[t] -> X[t + 1]``, the last row is the continuation of
            the chattering signal (so ``z_t = [x_t, u_t]`` exists at every snapshot).
        """
        return collect_rosbot(
            self.n_trials,
            self.n_holds,
            rng=rng,
            params=params,
            v_range=(float(self.v_range[0]), float(self.v_range[1])),
            omega_range=(float(self.omega_range[0]), float(self.omega_range[1])),
            hold_steps=(int(self.hold_steps[0]), int(self.hold_steps[1])),
            pose0=np.asarray(start_pose, dtype=float),
        )
