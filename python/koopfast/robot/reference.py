"""Reference paths for the robot's tracking controllers.

A :class:`Reference` is a path sampled on the control grid (one sample per command hold): poses
``(x, y, theta)`` with the heading the direction of motion (continuous, never wrapped), and the
feedforward speeds ``(v, omega)`` the nominal law needs. :func:`as_reference` turns any of

* a :class:`Reference` (returned as is);
* a time-stamped pose sequence ``(t, poses)`` or ``(t, poses, velocities)``: ``t`` (n,) increasing,
  ``poses`` (n, 2) positions or (n, 3) poses, ``velocities`` (n, 2) ``(v, omega)``; headings and
  velocities not given are computed from the samples by finite differences, and the sequence is
  interpolated onto the control grid if its stamps are not on it;
* a callable ``t -> pose`` (positions or poses, for an array of times (n,) returning (n, 2) or
  (n, 3)) with a ``duration``; its derivatives come from central differences unless a callable
  ``velocities(t) -> (n, 2)`` is given;

into one. Built-ins: :func:`semicircle` (the paper's test path), :func:`figure_eight` and
:func:`line_with_turn`; :data:`BUILTIN` maps their names to them.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .. import _core

__all__ = [
    "BUILTIN",
    "Reference",
    "as_reference",
    "figure_eight",
    "line_with_turn",
    "semicircle",
]


@dataclass(frozen=True, eq=False)
class Reference:
    """A reference path sampled every ``dt`` seconds, with its feedforward.

    Attributes
    ----------
    t : ndarray, shape (n,)
        Times [s], ``t[k] = t[0] + k dt``.
    xy : ndarray, shape (n, 2)
        Positions [m].
    theta : ndarray, shape (n,)
        Heading [rad]: the direction of motion, continuous (unwrapped).
    v : ndarray, shape (n,)
        Feedforward linear speed [m/s] (``>= 0``: the path is travelled forwards).
    omega : ndarray, shape (n,)
        Feedforward yaw rate [rad/s], ``d theta / dt``.
    name : str
        Label in reports.
    """

    t: np.ndarray
    xy: np.ndarray
    theta: np.ndarray
    v: np.ndarray
    omega: np.ndarray
    name: str = "reference"

    def __post_init__(self) -> None:
        n = np.shape(self.t)[0] if np.ndim(self.t) == 1 else -1
        if n < 2:
            raise _core.ShapeError(f"a reference needs t of shape (n,) with n >= 2, got {n}")
        for what, a, shape in (
            ("xy", self.xy, (n, 2)),
            ("theta", self.theta, (n,)),
            ("v", self.v, (n,)),
            ("omega", self.omega, (n,)),
        ):
            if np.shape(a) != shape:
                raise _core.ShapeError(
                    f"reference {what} must have shape {shape}, got {np.shape(a)}"
                )
        for what in ("t", "xy", "theta", "v", "omega"):
            a = np.array(getattr(self, what), dtype=np.float64)
            if not np.isfinite(a).all():
                raise _core.NonFiniteError(f"reference {what} has NaN or infinite values")
            a.flags.writeable = False
            object.__setattr__(self, what, a)
        steps = np.diff(self.t)
        if steps.min() <= 0 or np.ptp(steps) > 1e-9 * max(1.0, float(np.abs(self.t).max())):
            raise _core.KoopfastError("reference times must be evenly spaced and increasing")

    @property
    def dt(self) -> float:
        """Sampling period [s] (the command hold)."""
        return float(self.t[1] - self.t[0])

    @property
    def duration(self) -> float:
        return float(self.t[-1] - self.t[0])

    @property
    def poses(self) -> np.ndarray:
        """Reference poses ``(x, y, theta)``, shape (n, 3)."""
        return np.column_stack([self.xy, self.theta])

    @property
    def commands(self) -> np.ndarray:
        """Feedforward commands ``(v, omega)``, shape (n, 2)."""
        return np.column_stack([self.v, self.omega])

    @property
    def start_pose(self) -> np.ndarray:
        """``(x, y, theta)`` at ``t[0]``, shape (3,)."""
        return self.poses[0]

    def step_index(self, k) -> int:
        """``k`` as a control step of this reference: an integer in ``0 .. n - 1`` (a negative
        step would silently index from the end)."""
        i = operator.index(k)
        if not 0 <= i < len(self):
            raise _core.KoopfastError(
                f"step k must be in 0..{len(self) - 1} (the reference has {len(self)} samples), "
                f"got {k!r}"
            )
        return i

    def pose_ahead(self, k: int, holds: int) -> np.ndarray:
        """The reference pose (3,) ``holds`` holds after sample ``k``. Past the last sample the
        path continues along the arc of its last feedforward ``(v, omega)`` (a target beyond
        the end then still asks for the path's own motion, not for a stop)."""
        j = self.step_index(k) + operator.index(holds)
        n = len(self)
        if j < n:
            return np.array([self.xy[j, 0], self.xy[j, 1], self.theta[j]])
        tau = (j - n + 1) * self.dt
        v, w, th = float(self.v[-1]), float(self.omega[-1]), float(self.theta[-1])
        half = 0.5 * w * tau
        chord = v * tau * (math.sin(half) / half if abs(half) > 1e-12 else 1.0)
        return np.array(
            [
                self.xy[-1, 0] + chord * math.cos(th + half),
                self.xy[-1, 1] + chord * math.sin(th + half),
                th + 2 * half,
            ]
        )

    def __len__(self) -> int:
        return int(self.t.size)

    # -- constructors --------------------------------------------------------------------------
    @classmethod
    def from_poses(
        cls,
        t: ArrayLike,
        poses: ArrayLike,
        velocities: ArrayLike | None = None,
        dt: float | None = None,
        name: str = "reference",
    ) -> Reference:
        """From a time-stamped pose sequence.

        Parameters
        ----------
        t : array_like, shape (n,)
            Increasing times [s].
        poses : array_like, shape (n, 2) or (n, 3)
            Positions, or poses with headings (headings are unwrapped here). Missing headings are
            the direction of motion (finite differences; carried over where the path stops).
        velocities : array_like, shape (n, 2), optional
            Feedforward ``(v, omega)``; default: from finite differences of the poses
            (``v = |d xy / dt|``, ``omega = d theta / dt``, second order in the sample spacing).
        dt : float, optional
            Control grid; default: the mean spacing of ``t``. Samples not on the grid
            ``t[0] + k dt`` are interpolated linearly (positions, unwrapped heading, speeds).
        """
        t = np.asarray(t, dtype=np.float64)
        p = np.asarray(poses, dtype=np.float64)
        if t.ndim != 1 or t.size < 3:
            raise _core.ShapeError(f"t must have shape (n,) with n >= 3, got {t.shape}")
        if p.ndim != 2 or p.shape[0] != t.size or p.shape[1] not in (2, 3):
            raise _core.ShapeError(
                f"poses must have shape ({t.size}, 2) or ({t.size}, 3), got {p.shape}"
            )
        if not (np.isfinite(t).all() and np.isfinite(p).all()):
            raise _core.NonFiniteError("t and poses must be finite")
        if np.any(np.diff(t) <= 0):
            raise _core.KoopfastError("t must be strictly increasing")
        d = np.gradient(p[:, :2], t, axis=0, edge_order=2)
        if p.shape[1] == 3:
            theta = np.unwrap(p[:, 2])
        else:
            theta = _heading(d)
        if velocities is None:
            v = np.hypot(d[:, 0], d[:, 1])
            omega = np.gradient(theta, t, edge_order=2)
        else:
            vel = np.asarray(velocities, dtype=np.float64)
            if vel.shape != (t.size, 2):
                raise _core.ShapeError(f"velocities must have shape ({t.size}, 2), got {vel.shape}")
            v, omega = vel[:, 0], vel[:, 1]
        step = float(np.mean(np.diff(t))) if dt is None else _check_dt(dt)
        n = _check_samples(
            int(math.floor((t[-1] - t[0]) / step + 1e-9)) + 1,
            f"span / dt = {t[-1] - t[0]:g} / {step:g}",
        )
        grid = t[0] + step * np.arange(n)
        if n == t.size and np.allclose(grid, t, rtol=0, atol=1e-9 * max(1.0, abs(t[-1]))):
            return cls(grid, p[:, :2], theta, v, omega, name)
        interp = lambda y: np.interp(grid, t, y)  # noqa: E731
        xy = np.column_stack([interp(p[:, 0]), interp(p[:, 1])])
        return cls(grid, xy, interp(theta), interp(v), interp(omega), name)

    @classmethod
    def from_function(
        cls,
        f: Callable[[np.ndarray], ArrayLike],
        duration: float,
        dt: float = 0.1,
        velocities: Callable[[np.ndarray], ArrayLike] | None = None,
        t0: float = 0.0,
        name: str = "reference",
    ) -> Reference:
        """From a callable ``f(t) -> positions (n, 2) or poses (n, 3)`` for times ``t`` (n,).

        Sampled at ``t0 + k dt`` for ``k dt <= duration``. Without ``velocities(t) -> (n, 2)``
        the heading (if not given by ``f``) and the feedforward come from central differences
        of ``f`` with a step of ``1e-4 dt``: heading ``atan2(y', x')``, ``v = |(x', y')|``,
        ``omega = (x' y'' - y' x'') / v^2`` (or ``theta'`` when ``f`` gives the heading).
        """
        step = _check_dt(dt)
        if not (math.isfinite(duration) and duration >= step):
            raise _core.KoopfastError(f"duration must be >= dt = {step}, got {duration!r}")
        n = _check_samples(
            int(math.floor(duration / step + 1e-9)) + 1, f"duration / dt = {duration:g} / {step:g}"
        )
        t = t0 + step * np.arange(n)
        h = 1e-4 * step

        def call(tt):
            out = np.asarray(f(tt), dtype=np.float64)
            if out.ndim != 2 or out.shape[0] != tt.size or out.shape[1] not in (2, 3):
                raise _core.ShapeError(
                    f"the reference function must return shape ({tt.size}, 2) or ({tt.size}, 3) "
                    f"for {tt.size} times, got {out.shape}"
                )
            return out

        p0, pp, pm = call(t), call(t + h), call(t - h)
        d1 = (pp - pm) / (2 * h)
        d2 = (pp - 2 * p0 + pm) / (h * h)
        if p0.shape[1] == 3:
            theta = np.unwrap(p0[:, 2])
        else:
            theta = _heading(d1[:, :2])
        if velocities is not None:
            vel = np.asarray(velocities(t), dtype=np.float64)
            if vel.shape != (n, 2):
                raise _core.ShapeError(f"velocities(t) must return shape ({n}, 2), got {vel.shape}")
            v, omega = vel[:, 0], vel[:, 1]
        else:
            v = np.hypot(d1[:, 0], d1[:, 1])
            if p0.shape[1] == 3:
                omega = d1[:, 2]
            else:
                cross = d1[:, 0] * d2[:, 1] - d1[:, 1] * d2[:, 0]
                omega = np.divide(cross, v * v, out=np.zeros(n), where=v > 0)
        return cls(t, p0[:, :2], theta, v, omega, name)


def _check_dt(dt: float, name: str = "dt") -> float:
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise _core.KoopfastError(f"{name} must be a positive number, got {dt!r}")
    return dt


#: Bytes per reference sample budgeted against the core's memory limit: the reference's own
#: arrays and the temporaries of its construction (about 30 float64 per sample).
_BYTES_PER_SAMPLE = 256


def _check_samples(n: int, cause: str) -> int:
    """Refuses a reference of ``n`` samples whose construction would exceed the core's memory
    limit (``koopfast.set_memory_limit``), naming the size and what causes it."""
    need = n * _BYTES_PER_SAMPLE
    limit = _core.memory_limit()
    if need > limit:
        raise _core.ResourceLimitError(
            f"the reference would need {need / 2**30:.2f} GiB at {n:,} samples ({cause}), above "
            f"the memory limit of {limit / 2**30:.2f} GiB: shorten the path or lengthen the "
            "sampling period, or raise the limit (set_memory_limit, or the KOOPFAST_MEMORY_LIMIT "
            "environment variable)"
        )
    return n


def _heading(d: np.ndarray) -> np.ndarray:
    """Continuous direction of motion of the velocity rows ``d`` (n, 2); where the path stops
    (speed 0) the heading of the nearest moving sample is carried over."""
    speed = np.hypot(d[:, 0], d[:, 1])
    moving = speed > 1e-12 * max(float(speed.max()), 1e-300)
    if not moving.any():
        raise _core.KoopfastError("the path never moves: its heading is undefined")
    idx = np.arange(len(d))
    src = idx[moving]
    nearest = src[np.clip(np.searchsorted(src, idx), 0, len(src) - 1)]
    ang = np.arctan2(d[nearest, 1], d[nearest, 0])
    return np.unwrap(ang)


def as_reference(obj, dt: float = 0.1, duration: float | None = None) -> Reference:
    """Any reference (see the module docstring) as a :class:`Reference` on the grid ``dt``.

    A :class:`Reference` must already be sampled every ``dt``; a callable needs ``duration``.
    """
    if isinstance(obj, Reference):
        if not math.isclose(obj.dt, float(dt), rel_tol=1e-9):
            raise _core.KoopfastError(
                f"the reference is sampled every {obj.dt:g} s, the controller holds commands for "
                f"{float(dt):g} s"
            )
        return obj
    if callable(obj):
        if duration is None:
            raise _core.KoopfastError("a reference given as a callable needs a duration")
        return Reference.from_function(obj, duration, dt)
    if isinstance(obj, (tuple, list)) and len(obj) in (2, 3):
        velocities = obj[2] if len(obj) == 3 else None
        return Reference.from_poses(obj[0], obj[1], velocities, dt=dt)
    raise TypeError(
        "a reference must be a Reference, a callable t -> pose or a tuple "
        f"(t, poses[, velocities]), got {type(obj).__name__}"
    )


# -- built-ins ---------------------------------------------------------------------------------
def semicircle(period: float = 20.0, dt: float = 0.1) -> Reference:
    """The paper's test path ``[sin(2 pi t / T), 1 - cos(2 pi t / T)]`` for ``t in [0, T/2]``.

    The upper half of the unit circle centred at ``(0, 1)``, travelled counter-clockwise from
    the origin with heading 0; feedforward ``v = omega = 2 pi / T``.
    """
    period = float(period)
    if not (math.isfinite(period) and period > 0):
        raise _core.KoopfastError(f"period must be > 0, got {period!r}")
    step = _check_dt(dt)
    if step > period / 2:
        raise _core.KoopfastError(f"dt must be in (0, period/2], got {dt!r}")
    n = _check_samples(
        int(math.floor(0.5 * period / step + 1e-9)) + 1,
        f"period / 2 / dt = {period:g} / 2 / {step:g}",
    )
    t = np.arange(n) * step
    w = 2.0 * np.pi / period
    xy = np.column_stack([np.sin(w * t), 1.0 - np.cos(w * t)])
    return Reference(t, xy, w * t, np.full(n, w), np.full(n, w), "semicircle")


def figure_eight(period: float = 30.0, size: float = 1.0, dt: float = 0.1) -> Reference:
    """A figure-eight (lemniscate of Gerono) ``[a sin(w t), (a / 2) sin(2 w t)]``, ``w = 2 pi / T``,
    one full period from the origin (heading pi/4), crossing itself at the origin at ``T / 2``.

    Analytic feedforward: ``v = a w sqrt(cos^2 wt + cos^2 2wt)`` (never 0),
    ``omega = (x' y'' - y' x'') / v^2``.
    """
    period, a = float(period), float(size)
    if not (math.isfinite(period) and period > 0 and math.isfinite(a) and a > 0):
        raise _core.KoopfastError(f"period and size must be > 0, got {period!r}, {size!r}")
    step = _check_dt(dt)
    n = _check_samples(
        int(math.floor(period / step + 1e-9)) + 1, f"period / dt = {period:g} / {step:g}"
    )
    t = np.arange(n) * step
    w = 2.0 * np.pi / period
    s1, c1, s2, c2 = np.sin(w * t), np.cos(w * t), np.sin(2 * w * t), np.cos(2 * w * t)
    xy = np.column_stack([a * s1, 0.5 * a * s2])
    dx, dy = a * w * c1, a * w * c2
    ddx, ddy = -a * w * w * s1, -2.0 * a * w * w * s2
    v = np.hypot(dx, dy)
    omega = (dx * ddy - dy * ddx) / (v * v)
    theta = np.unwrap(np.arctan2(dy, dx))
    return Reference(t, xy, theta, v, omega, "figure_eight")


def line_with_turn(
    speed: float = 0.3,
    first: float = 1.0,
    radius: float = 0.5,
    angle: float = math.pi / 2,
    second: float = 1.0,
    dt: float = 0.1,
) -> Reference:
    """A straight line along x of length ``first``, a turn of ``angle`` (left if positive) on a
    circle of ``radius``, then a straight line of length ``second``; travelled from the origin at
    constant ``speed``. Feedforward ``v = speed``, ``omega = +-speed / radius`` on the arc, 0 on
    the lines (a step change: the nominal law sees it one hold at a time).
    """
    for what, val in (("speed", speed), ("radius", radius)):
        if not (math.isfinite(val) and val > 0):
            raise _core.KoopfastError(f"{what} must be > 0, got {val!r}")
    for what, val in (("first", first), ("second", second)):
        if not (math.isfinite(val) and val >= 0):
            raise _core.KoopfastError(f"{what} must be >= 0, got {val!r}")
    if not (math.isfinite(angle) and angle != 0):
        raise _core.KoopfastError(f"angle must be finite and nonzero, got {angle!r}")
    step = _check_dt(dt)
    sgn = math.copysign(1.0, angle)
    arc = radius * abs(angle)
    total = first + arc + second
    n = _check_samples(
        int(math.floor(total / speed / step + 1e-9)) + 1,
        f"length / speed / dt = {total:g} / {speed:g} / {step:g}",
    )
    t = np.arange(n) * step
    s = speed * t  # arc length travelled
    x, y, th, om = np.empty(n), np.empty(n), np.empty(n), np.zeros(n)
    a = s <= first
    x[a], y[a], th[a] = s[a], 0.0, 0.0
    b = (s > first) & (s <= first + arc)
    phi = sgn * (s[b] - first) / radius  # heading on the arc
    x[b] = first + sgn * radius * np.sin(phi)
    y[b] = sgn * radius * (1.0 - np.cos(phi))
    th[b] = phi
    om[b] = sgn * speed / radius
    c = s > first + arc
    ex, ey = first + sgn * radius * math.sin(angle), sgn * radius * (1.0 - math.cos(angle))
    x[c] = ex + (s[c] - first - arc) * math.cos(angle)
    y[c] = ey + (s[c] - first - arc) * math.sin(angle)
    th[c] = angle
    return Reference(t, np.column_stack([x, y]), th, np.full(n, float(speed)), om, "line_with_turn")


#: name -> builder of the built-in references (each takes ``dt=``).
BUILTIN: dict[str, Callable[..., Reference]] = {
    "semicircle": semicircle,
    "figure_eight": figure_eight,
    "line_with_turn": line_with_turn,
}
