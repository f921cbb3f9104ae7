"""A simulated ROSbot 2.0 (unicycle) standing in for the paper's Gazebo robot (Sec. VI-B).

State (pose) ``(x, y, theta)`` in metres and radians; command ``(v, omega)`` in m/s and
rad/s, held for ``hold = 0.1`` s (one Koopman sample) and integrated at ``rate = 100``
Hz. Per substep of length ``dt = 1 / rate`` the plant

1. saturates the held command to ``|v| <= v_max`` and ``|omega| <= omega_max``;
2. slews its actual speeds towards the saturated command by at most
   ``accel_limit * dt`` (linear) and ``alpha_limit * dt`` (angular, off by default) --
   the firmware's acceleration ramp; the actual speeds are internal plant state that
   persists across holds;
3. scales them by the skid-steering/tyre gains: ``v_eff = distance_gain * v``,
   ``omega_eff = yaw_gain * omega``;
4. moves along the exact unicycle arc for constant ``(v_eff, omega_eff)`` over ``dt``
   (so with ideal parameters and a constant command the motion is exactly a line or
   a circle of radius ``v / omega``);
5. optionally adds Gaussian process noise with per-component std ``process_noise_std``.

``theta`` is kept continuous (unwrapped, never folded to ``(-pi, pi]``): a Koopman
dictionary would typically use ``sin``/``cos`` of it, but a continuous state is what
makes finite differences, interpolation and linear x-y prediction well behaved; a
``2 pi`` jump would look like a huge, spurious state change to EDMD.

The controller of the robot study is designed on the ideal unicycle
(:meth:`RosbotParams.ideal`), whereas the default plant is not ideal.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import ClassVar

import numpy as np
from numpy.typing import ArrayLike

from ..noise import as_rng as _as_rng

__all__ = [
    "RosbotParams",
    "Rosbot",
    "collect_rosbot",
    "wrap_angle",
]


def wrap_angle(a: ArrayLike) -> np.ndarray:
    """Wrap angles to ``[-pi, pi)``; same shape as ``a``."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi


@dataclass(frozen=True)
class RosbotParams:
    """Plant parameters of the simulated ROSbot 2.0.

    Parameters
    ----------
    hold : float, default 0.1
        Command hold time / Koopman sampling period [s].
    rate : float, default 100.0
        Integration rate [Hz]; ``hold * rate`` must be an integer (substeps per hold).
    v_max : float, default 1.0
        Linear speed limit [m/s] (ROSbot 2.0 firmware limit).
    omega_max : float, default 3.0
        Yaw-rate limit [rad/s] (a sensible default for a skid-steered robot of this size;
        not stated by the paper).
    accel_limit : float, default 1.5
        Linear acceleration ramp [m/s^2]; ``inf`` disables the ramp.
    alpha_limit : float, default inf
        Angular acceleration ramp [rad/s^2]; off by default.
    yaw_gain : float, default 1/1.106
        Realized / commanded yaw rate (skid steering).
    distance_gain : float, default 1/1.042
        Realized / commanded distance (tyre deflation).
    process_noise_std : float or tuple of 3 floats, default 0.0
        Std of Gaussian noise added to ``(x, y, theta)`` after every substep.
    """

    hold: float = 0.1
    rate: float = 100.0
    v_max: float = 1.0
    omega_max: float = 3.0
    accel_limit: float = 1.5
    alpha_limit: float = math.inf
    yaw_gain: float = 1.0 / 1.106
    distance_gain: float = 1.0 / 1.042
    process_noise_std: float | tuple[float, float, float] = 0.0

    nx: ClassVar[int] = 3
    nu: ClassVar[int] = 2

    def __post_init__(self) -> None:
        for name in ("hold", "rate", "v_max", "omega_max", "accel_limit", "alpha_limit"):
            val = getattr(self, name)
            if math.isnan(val) or val <= 0:
                raise ValueError(f"RosbotParams.{name} must be > 0, got {val!r}")
        if not (math.isfinite(self.hold) and math.isfinite(self.rate)):
            raise ValueError("RosbotParams.hold and rate must be finite")
        n = self.hold * self.rate
        if abs(n - round(n)) > 1e-9 or round(n) < 1:
            raise ValueError(f"hold * rate must be a positive integer, got {n!r}")
        for name in ("yaw_gain", "distance_gain"):
            val = getattr(self, name)
            if not math.isfinite(val):
                raise ValueError(f"RosbotParams.{name} must be finite, got {val!r}")
        std = np.broadcast_to(np.asarray(self.process_noise_std, dtype=float), (3,))
        if not np.isfinite(std).all() or np.any(std < 0):
            raise ValueError(f"process_noise_std must be finite and >= 0, got {std}")

    @property
    def substeps(self) -> int:
        """Integration substeps per hold, ``hold * rate``."""
        return int(round(self.hold * self.rate))

    @property
    def dt(self) -> float:
        """Substep length ``1 / rate`` [s]."""
        return 1.0 / self.rate

    @classmethod
    def ideal(cls, hold: float = 0.1, rate: float = 100.0) -> RosbotParams:
        """The ideal unicycle: no limits, no ramp, unit gains, no noise."""
        return cls(
            hold=hold,
            rate=rate,
            v_max=math.inf,
            omega_max=math.inf,
            accel_limit=math.inf,
            alpha_limit=math.inf,
            yaw_gain=1.0,
            distance_gain=1.0,
            process_noise_std=0.0,
        )

    def with_(self, **changes: float) -> RosbotParams:
        """Copy with some fields replaced (``dataclasses.replace``)."""
        return replace(self, **changes)


def _as_pose(pose: ArrayLike) -> np.ndarray:
    p = np.asarray(pose, dtype=float)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise ValueError(f"pose must be a finite array (x, y, theta) of shape (3,), got {pose!r}")
    return p


def _slew(actual: float, target: float, max_delta: float) -> float:
    d = target - actual
    if d > max_delta:
        return actual + max_delta
    if d < -max_delta:
        return actual - max_delta
    return target


class Rosbot:
    """Simulated ROSbot 2.0 plant with internal actual-speed state.

    Parameters
    ----------
    params : RosbotParams, optional
        Plant parameters (default: the non-ideal defaults of :class:`RosbotParams`).
    rng : numpy.random.Generator or int or None
        Generator for the process noise (only used if ``process_noise_std > 0``).

    Attributes
    ----------
    pose : ndarray, shape (3,)
        Current ``(x, y, theta)``, theta unwrapped.
    velocity : ndarray, shape (2,)
        Current actual (pre-gain) ``(v, omega)`` of the ramp.
    """

    def __init__(
        self, params: RosbotParams | None = None, rng: np.random.Generator | int | None = None
    ) -> None:
        self.params = RosbotParams() if params is None else params
        self.rng = _as_rng(rng)
        self._std = np.broadcast_to(
            np.asarray(self.params.process_noise_std, dtype=float), (3,)
        ).copy()
        self.reset()

    @property
    def pose(self) -> np.ndarray:
        return np.array([self._x, self._y, self._th])

    @property
    def velocity(self) -> np.ndarray:
        return np.array([self._v, self._w])

    def reset(self, pose: ArrayLike = (0.0, 0.0, 0.0), velocity: ArrayLike = (0.0, 0.0)) -> None:
        """Place the robot at ``pose`` (3,) with actual speeds ``velocity`` (2,) (at rest)."""
        p = _as_pose(pose)
        vel = np.asarray(velocity, dtype=float)
        if vel.shape != (2,) or not np.isfinite(vel).all():
            raise ValueError(f"velocity must be a finite array of shape (2,), got {velocity!r}")
        self._x, self._y, self._th = (float(c) for c in p)
        self._v, self._w = (float(c) for c in vel)

    def step(self, command: ArrayLike) -> np.ndarray:
        """Apply ``command = (v, omega)`` for one hold and return the new pose.

        Parameters
        ----------
        command : array_like, shape (2,)
            Commanded linear [m/s] and angular [rad/s] speed, held for ``params.hold``.

        Returns
        -------
        ndarray, shape (3,)
            Pose ``(x, y, theta)`` after the hold.
        """
        c = np.asarray(command, dtype=float)
        if c.shape != (2,) or not np.isfinite(c).all():
            raise ValueError(f"command must be a finite array (v, omega) of shape (2,), got {c}")
        p = self.params
        dt = p.dt
        v_cmd = min(max(float(c[0]), -p.v_max), p.v_max)
        w_cmd = min(max(float(c[1]), -p.omega_max), p.omega_max)
        dv = p.accel_limit * dt
        dw = p.alpha_limit * dt
        noisy = bool(np.any(self._std > 0))
        x, y, th, v, w = self._x, self._y, self._th, self._v, self._w
        for _ in range(p.substeps):
            v = _slew(v, v_cmd, dv)
            w = _slew(w, w_cmd, dw)
            ve = p.distance_gain * v
            we = p.yaw_gain * w
            half = 0.5 * we * dt
            # exact arc: chord length ve*dt*sin(half)/half along heading th + half
            chord = ve * dt * (math.sin(half) / half if abs(half) > 1e-12 else 1.0)
            x += chord * math.cos(th + half)
            y += chord * math.sin(th + half)
            th += 2.0 * half
            if noisy:
                e = self.rng.normal(0.0, self._std)
                x += float(e[0])
                y += float(e[1])
                th += float(e[2])
        self._x, self._y, self._th, self._v, self._w = x, y, th, v, w
        return self.pose

    def simulate(self, pose0: ArrayLike, commands: ArrayLike) -> np.ndarray:
        """Reset at ``pose0`` (at rest) and apply a command sequence.

        Parameters
        ----------
        pose0 : array_like, shape (3,)
            Initial pose.
        commands : array_like, shape (T, 2)
            Commands, each held for one hold period.

        Returns
        -------
        ndarray, shape (T + 1, 3)
            Poses at the hold instants, starting with ``pose0``.
        """
        cmds = np.asarray(commands, dtype=float)
        if cmds.ndim != 2 or cmds.shape[1] != 2:
            raise ValueError(f"commands must have shape (T, 2), got {cmds.shape}")
        self.reset(pose0)
        out = np.empty((cmds.shape[0] + 1, 3))
        out[0] = self.pose
        for t in range(cmds.shape[0]):
            out[t + 1] = self.step(cmds[t])
        return out


def _chattering(
    n: int,
    rng: np.random.Generator,
    v_range: tuple[float, float],
    omega_range: tuple[float, float],
    hold_steps: tuple[int, int],
) -> np.ndarray:
    U = np.empty((n, 2))
    t = 0
    lo, hi = hold_steps
    while t < n:
        k = int(rng.integers(lo, hi + 1))
        U[t : t + k, 0] = rng.uniform(*v_range)
        U[t : t + k, 1] = rng.uniform(*omega_range)
        t += k
    return U


def collect_rosbot(
    n_trials: int,
    n_steps: int,
    rng: np.random.Generator | int | None = None,
    params: RosbotParams | None = None,
    v_range: tuple[float, float] = (0.0, 0.8),
    omega_range: tuple[float, float] = (-1.5, 1.5),
    hold_steps: int | tuple[int, int] = (1, 5),
    pose0: ArrayLike | None = None,
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Open-loop training trials with random chattering commands.

    Each trial starts at rest. Commands are piecewise constant: a new
    ``(v, omega) ~ U[v_range] x U[omega_range]`` is drawn and held for a random number of
    holds, uniform on the integers ``hold_steps = (k_min, k_max)`` (or exactly ``k`` if
    an int).

    Parameters
    ----------
    n_trials : int
        Number of trials (the paper uses 10).
    n_steps : int
        Transitions per trial ``T``.
    rng : numpy.random.Generator or int or None
        Random generator or seed (commands, initial poses, process noise).
    params : RosbotParams, optional
        Plant parameters (default: the non-ideal :class:`RosbotParams`).
    v_range, omega_range : (float, float)
        Command ranges [m/s], [rad/s].
    hold_steps : int or (int, int), default (1, 5)
        Duration of each constant command segment, in holds.
    pose0 : array_like, shape (3,) or (n_trials, 3), optional
        Initial poses. Default: ``x, y ~ U[-0.5, 0.5]``, ``theta ~ U[-pi, pi)``.

    Returns
    -------
    X : list of ndarray, shape (n_steps + 1, 3)
        Poses per trial (theta unwrapped).
    U : list of ndarray, shape (n_steps + 1, 2)
        Commands per trial; row ``t`` drives ``X[t] -> X[t + 1]``. The last row is a
        filler (the continuation of the chattering signal) so that ``z_t = [x_t, u_t]``
        exists for every snapshot.
    """
    if int(n_trials) != n_trials or n_trials < 1:
        raise ValueError(f"n_trials must be a positive integer, got {n_trials!r}")
    if int(n_steps) != n_steps or n_steps < 1:
        raise ValueError(f"n_steps must be a positive integer, got {n_steps!r}")
    ks = (hold_steps, hold_steps) if isinstance(hold_steps, (int, np.integer)) else hold_steps
    k_lo, k_hi = (int(k) for k in ks)
    if k_lo < 1 or k_hi < k_lo:
        raise ValueError(f"hold_steps must be >= 1 with min <= max, got {hold_steps!r}")
    for name, r in (("v_range", v_range), ("omega_range", omega_range)):
        if len(r) != 2 or not np.isfinite(r).all() or r[1] < r[0]:
            raise ValueError(f"{name} must be a finite (low, high) with low <= high, got {r!r}")
    gen = _as_rng(rng)
    if pose0 is None:
        poses = np.column_stack(
            [
                gen.uniform(-0.5, 0.5, n_trials),
                gen.uniform(-0.5, 0.5, n_trials),
                gen.uniform(-np.pi, np.pi, n_trials),
            ]
        )
    else:
        poses = np.broadcast_to(np.asarray(pose0, dtype=float), (int(n_trials), 3))
    robot = Rosbot(params, rng=gen)
    Xs: list[np.ndarray] = []
    Us: list[np.ndarray] = []
    for i in range(int(n_trials)):
        U = _chattering(int(n_steps) + 1, gen, v_range, omega_range, (k_lo, k_hi))
        Xs.append(robot.simulate(poses[i], U[:-1]))
        Us.append(U)
    return Xs, Us
