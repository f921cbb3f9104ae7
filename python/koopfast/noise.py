"""Measurement-noise models for the training states.

Every model is a small frozen dataclass exposing

* ``nx`` -- number of states it applies to,
* ``mean`` -- ndarray, shape (nx,), the expected noise ``E[dx]``,
* ``covariance`` -- ndarray, shape (nx, nx), ``Cov[dx]``,
* ``sample(shape_or_n, rng)`` -- i.i.d. draws, shape ``(n, nx)`` (or ``shape + (nx,)``).

Noise is independent across snapshots and is added to the states only (the
inputs are assumed exact). The paper's model is :func:`paper_uniform`: per state,
uniform on ``[0, c * scale]``.

A model with ``nx == 1`` (built from scalars) is broadcast over every state by
:func:`add_noise`, independently per state; use :meth:`expand` to obtain the
equivalent ``nx``-state model (e.g. to pass its moments to an estimator).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from . import _core
from ._validation import as_real_array

__all__ = [
    "NoiseModel",
    "UniformNoise",
    "GaussianNoise",
    "SampledNoise",
    "paper_uniform",
    "add_noise",
]


def as_rng(rng) -> np.random.Generator:
    """A numpy Generator from a Generator, a seed, a SeedSequence or None."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is not None and (
        isinstance(rng, bool) or not isinstance(rng, (int, np.integer, np.random.SeedSequence))
    ):
        raise TypeError(
            f"rng must be a numpy Generator, an integer seed, a SeedSequence or None, got {rng!r}"
        )
    if isinstance(rng, (int, np.integer)) and rng < 0:
        raise _core.KoopfastError(f"rng must be a seed >= 0, got {rng!r}")
    return np.random.default_rng(rng)


def _vector(name: str, value: ArrayLike) -> np.ndarray:
    arr = np.atleast_1d(as_real_array(value, name))
    if arr.ndim != 1 or arr.size == 0:
        raise _core.ShapeError(f"{name} must be a scalar or a 1-D array, got shape {arr.shape}")
    return arr


def _pair(name_a: str, a: ArrayLike, name_b: str, b: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    va, vb = _vector(name_a, a), _vector(name_b, b)
    try:
        va, vb = np.broadcast_arrays(va, vb)
    except ValueError:
        raise _core.ShapeError(
            f"{name_a} (length {va.size}) and {name_b} (length {vb.size}) do not broadcast"
        ) from None
    return va.copy(), vb.copy()


def _sample_shape(shape_or_n: int | Sequence[int]) -> tuple[int, ...]:
    if isinstance(shape_or_n, (int, np.integer)):
        shape: tuple[int, ...] = (int(shape_or_n),)
    else:
        shape = tuple(int(s) for s in shape_or_n)
    if any(s < 0 for s in shape):
        raise _core.KoopfastError(f"sample shape must be non-negative, got {shape_or_n!r}")
    return shape


def _finite_moments(core: _core.NoiseModel, what: str) -> _core.NoiseModel:
    """``core``, or an error when its mean or covariance overflows (finite but huge parameters):
    every estimator would otherwise work with infinite moments."""
    if not (np.all(np.isfinite(core.mean)) and np.all(np.isfinite(core.covariance))):
        raise _core.NonFiniteError(
            f"the noise's mean or covariance overflows: {what} too large for float64"
        )
    return core


def _freeze(arr: np.ndarray) -> np.ndarray:
    arr.setflags(write=False)
    return arr


@runtime_checkable
class NoiseModel(Protocol):
    """What every noise model offers (see the module docstring)."""

    @property
    def nx(self) -> int: ...

    @property
    def mean(self) -> np.ndarray: ...

    @property
    def covariance(self) -> np.ndarray: ...

    def sample(
        self, shape_or_n: int | Sequence[int], rng: np.random.Generator | int | None = None
    ) -> np.ndarray: ...

    def expand(self, nx: int) -> NoiseModel: ...


@dataclass(frozen=True, eq=False)
class UniformNoise:
    """Independent per-state uniform noise ``dx_i ~ U[low_i, high_i]``.

    Parameters
    ----------
    low, high : float or array_like, shape (nx,)
        Bounds per state; scalars broadcast against arrays. ``high >= low``
        elementwise (equal bounds give a constant offset).

    Attributes
    ----------
    mean : ndarray, shape (nx,)
        ``(low + high) / 2``.
    covariance : ndarray, shape (nx, nx)
        ``diag((high - low)^2 / 12)``.
    """

    low: np.ndarray
    high: np.ndarray
    core: _core.NoiseModel = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        low, high = _pair("low", self.low, "high", self.high)
        core = _finite_moments(_core.NoiseModel.uniform(low, high), "low and high are")
        object.__setattr__(self, "core", core)
        object.__setattr__(self, "low", _freeze(low))
        object.__setattr__(self, "high", _freeze(high))

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.low.size)

    @property
    def mean(self) -> np.ndarray:
        """Noise mean, shape (nx,)."""
        return self.core.mean

    @property
    def covariance(self) -> np.ndarray:
        """Noise covariance, shape (nx, nx)."""
        return self.core.covariance

    def sample(
        self, shape_or_n: int | Sequence[int], rng: np.random.Generator | int | None = None
    ) -> np.ndarray:
        """Draw i.i.d. noise vectors.

        Parameters
        ----------
        shape_or_n : int or tuple of int
            Number of draws ``n`` (or a batch shape).
        rng : numpy.random.Generator or int or None
            Random generator or seed.

        Returns
        -------
        ndarray, shape (n, nx) or shape + (nx,)
        """
        shape = _sample_shape(shape_or_n)
        return as_rng(rng).uniform(self.low, self.high, size=(*shape, self.nx))

    def expand(self, nx: int) -> UniformNoise:
        """Same model on ``nx`` states (only from ``nx == 1`` or the same ``nx``)."""
        _check_expand(self.nx, nx)
        return UniformNoise(np.broadcast_to(self.low, (nx,)), np.broadcast_to(self.high, (nx,)))


@dataclass(frozen=True, eq=False)
class GaussianNoise:
    """Independent per-state Gaussian noise ``dx_i ~ N(mean_i, std_i^2)``.

    Parameters
    ----------
    mean : float or array_like, shape (nx,)
        Mean per state.
    std : float or array_like, shape (nx,)
        Standard deviation per state, ``>= 0``; broadcast against ``mean``.

    Attributes
    ----------
    covariance : ndarray, shape (nx, nx)
        ``diag(std^2)``.
    """

    mean: np.ndarray
    std: np.ndarray
    core: _core.NoiseModel = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        mean, std = _pair("mean", self.mean, "std", self.std)
        core = _finite_moments(_core.NoiseModel.gaussian(mean, std), "mean and std are")
        object.__setattr__(self, "core", core)
        object.__setattr__(self, "mean", _freeze(mean))
        object.__setattr__(self, "std", _freeze(std))

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.mean.size)

    @property
    def covariance(self) -> np.ndarray:
        """Noise covariance, shape (nx, nx)."""
        return self.core.covariance

    def sample(
        self, shape_or_n: int | Sequence[int], rng: np.random.Generator | int | None = None
    ) -> np.ndarray:
        """Draw i.i.d. noise vectors, shape ``(n, nx)`` or ``shape + (nx,)``."""
        shape = _sample_shape(shape_or_n)
        return as_rng(rng).normal(self.mean, self.std, size=(*shape, self.nx))

    def expand(self, nx: int) -> GaussianNoise:
        """Same model on ``nx`` states (only from ``nx == 1`` or the same ``nx``)."""
        _check_expand(self.nx, nx)
        return GaussianNoise(np.broadcast_to(self.mean, (nx,)), np.broadcast_to(self.std, (nx,)))


@dataclass(frozen=True, eq=False)
class SampledNoise:
    """Empirical noise model given by explicit samples.

    Use it for user-supplied noise samples or for the exact realized noise of a
    data set (e.g. the ``dX`` returned by ``add_noise(..., return_noise=True)``).

    Parameters
    ----------
    samples : array_like, shape (S, nx)
        Noise samples, one per row (a 1-D array is read as ``S`` samples of a
        single state).

    Attributes
    ----------
    mean : ndarray, shape (nx,)
        Sample mean.
    covariance : ndarray, shape (nx, nx)
        Sample covariance normalized by ``S`` (the covariance of the empirical
        distribution, which is exactly what :meth:`sample` draws from).
    """

    samples: np.ndarray
    mean: np.ndarray = field(init=False, repr=False)
    covariance: np.ndarray = field(init=False, repr=False)
    core: _core.NoiseModel = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        s = as_real_array(self.samples, "samples")
        if s.ndim == 1:
            s = s[:, None]
        if s.ndim != 2 or s.shape[0] == 0 or s.shape[1] == 0:
            raise _core.ShapeError(
                f"samples must have shape (S, nx) with S, nx >= 1, got {s.shape}"
            )
        s = _freeze(s.copy())
        core = _finite_moments(_core.NoiseModel.samples(s), "samples are")
        object.__setattr__(self, "samples", s)
        object.__setattr__(self, "core", core)
        object.__setattr__(self, "mean", core.mean)
        object.__setattr__(self, "covariance", core.covariance)

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.samples.shape[1])

    def sample(
        self, shape_or_n: int | Sequence[int], rng: np.random.Generator | int | None = None
    ) -> np.ndarray:
        """Draw rows of ``samples`` with replacement, shape ``(n, nx)`` or ``shape + (nx,)``."""
        shape = _sample_shape(shape_or_n)
        idx = as_rng(rng).integers(0, self.samples.shape[0], size=shape)
        return self.samples[idx]

    def expand(self, nx: int) -> SampledNoise:
        """Only the identity expansion is defined for sampled noise."""
        if nx != self.nx:
            raise _core.ShapeError(
                f"SampledNoise has {self.nx} states and cannot be expanded to {nx}; "
                "give samples with one column per state"
            )
        return self


def _check_expand(have: int, want: int) -> None:
    if want < 1 or (have != 1 and have != want):
        raise _core.ShapeError(f"cannot expand a noise model with {have} states to {want} states")


def paper_uniform(c: float, scale: ArrayLike) -> UniformNoise:
    """The paper's noise model: per state, uniform on ``[0, c * scale]``.

    Parameters
    ----------
    c : float
        Noise level, ``>= 0`` (e.g. 0.1, 0.2, 0.4 for Van der Pol; 0.25 ... 1.0
        for the robot).
    scale : float or array_like, shape (nx,)
        Per-state scale, ``>= 0``: ``|x(0)|`` of the training trajectory for Van
        der Pol; ``max |reference|`` on x and y and 0 on theta for the robot.

    Returns
    -------
    UniformNoise
        ``low = 0``, ``high = c * scale``; mean ``c scale / 2``, variance
        ``(c scale)^2 / 12`` per state.
    """
    c_arr = as_real_array(c, "c")
    if c_arr.ndim != 0 or not np.isfinite(c_arr) or c_arr < 0:
        raise _core.KoopfastError(f"c must be a finite scalar >= 0, got {c!r}")
    s = _vector("scale", scale)
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise _core.KoopfastError(f"scale must be finite and >= 0 (use |x(0)|), got {s}")
    with np.errstate(over="ignore"):
        high = float(c_arr) * s
    try:
        return UniformNoise(np.zeros_like(s), high)
    except _core.NonFiniteError:
        raise _core.NonFiniteError(
            f"c * scale is too large: the noise bounds or moments overflow (c = {c!r})"
        ) from None


def _noise_for(X: np.ndarray, noise: NoiseModel, rng: np.random.Generator) -> np.ndarray:
    if X.ndim != 2:
        raise _core.ShapeError(f"each trajectory must have shape (T, nx), got {X.shape}")
    if noise.nx == X.shape[1]:
        return noise.sample(X.shape[0], rng)
    if noise.nx == 1:
        return noise.sample(X.shape, rng)[..., 0]
    raise _core.ShapeError(
        f"noise model has {noise.nx} states but the trajectory has {X.shape[1]} columns"
    )


def add_noise(
    X: ArrayLike | Sequence[ArrayLike],
    noise: NoiseModel,
    rng: np.random.Generator | int | None = None,
    *,
    return_noise: bool = False,
) -> np.ndarray | list[np.ndarray] | tuple[np.ndarray | list[np.ndarray], ...]:
    """Noisy copy of one trajectory or of a list of trajectories.

    Parameters
    ----------
    X : array_like, shape (T, nx), or list of such arrays
        Clean states, one snapshot per row. A list (or tuple) is treated as
        several trajectories; a 2-D array as one.
    noise : UniformNoise, GaussianNoise or SampledNoise
        Noise model with ``nx`` states (or 1 state, broadcast independently over
        every column).
    rng : numpy.random.Generator or int or None
        Random generator or seed.
    return_noise : bool, default False
        Also return the realized noise ``dX`` (same structure as ``X``).

    Returns
    -------
    Xn : ndarray, shape (T, nx), or list of ndarray
        ``X + dX`` with i.i.d. noise rows ``dX``; same structure as ``X``.
    dX : ndarray or list of ndarray
        Only if ``return_noise``.
    """
    if not isinstance(noise, NoiseModel):
        raise TypeError(f"noise must be a noise model, got {type(noise).__name__}")
    gen = as_rng(rng)
    if isinstance(X, (list, tuple)):
        trajs = [_states(x, f"X[{k}]") for k, x in enumerate(X)]
        dXs = [_noise_for(x, noise, gen) for x in trajs]
        noisy = [
            _finite_sum(x, d, f"X[{k}]") for k, (x, d) in enumerate(zip(trajs, dXs, strict=True))
        ]
        return (noisy, dXs) if return_noise else noisy
    arr = _states(X, "X")
    dX = _noise_for(arr, noise, gen)
    one = _finite_sum(arr, dX, "X")
    return (one, dX) if return_noise else one


def _states(x, name: str) -> np.ndarray:
    arr = as_real_array(x, name)
    if not np.all(np.isfinite(arr)):
        raise _core.NonFiniteError(f"{name} has NaN or infinite values")
    return arr


def _finite_sum(x: np.ndarray, d: np.ndarray, name: str) -> np.ndarray:
    with np.errstate(over="ignore"):
        out = x + d
    if not np.all(np.isfinite(out)):
        raise _core.NonFiniteError(f"{name} plus the noise overflows")
    return out


def core_noise(noise, n: int) -> _core.NoiseModel:
    """The core noise model of a koopfast noise model on ``n`` noisy coordinates (a one-entry
    model is broadcast to all of them)."""
    from .noise_estimate import EstimatedNoise

    if isinstance(noise, EstimatedNoise):
        noise = noise.model
    if not isinstance(noise, (UniformNoise, GaussianNoise, SampledNoise)):
        raise TypeError(
            "noise must be a koopfast.noise model (UniformNoise, GaussianNoise, SampledNoise), "
            f"got {type(noise).__name__}"
        )
    try:
        noise = noise.expand(n)
    except _core.ShapeError as e:
        raise _core.ShapeError(f"the noise model does not fit {n} noisy coordinates: {e}") from e
    return noise.core
