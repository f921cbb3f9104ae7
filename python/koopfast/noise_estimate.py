"""The measurement noise estimated from the noisy trajectories themselves (method.md, "The noise
level from the data"): noise you don't have to know.

Measurement noise is white from snapshot to snapshot while the states are smooth at the sampling
rate, so the ``k``-th difference of a noisy coordinate has variance ``C(2k, k) s^2`` plus the
signal's own, which is small. The part of the differences that the inputs drive is removed by
regressing them on the inputs acting inside their window, and the residual variance gives
``s^2``. Trajectories are never differenced across their boundaries. The pass is one streaming,
mergeable sum in the core (:class:`NoiseAccumulator` for chunks and Dask).

The noise's **mean is not identifiable** this way (a constant offset is indistinguishable from
the signal): it is an argument, zero by default.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from . import _core
from ._validation import as_real_array, check_count, trajectories
from .noise import GaussianNoise, UniformNoise

__all__ = ["EstimatedNoise", "NoiseAccumulator", "WhiteNoiseWarning", "estimate_noise"]

#: The white-noise diagnostic warns where the estimates of orders ``k`` and ``k + 1`` differ by
#: more than this fraction, or the residuals' lag-1 autocorrelation is off its white-noise value
#: by more than this, and by more than ``WHITE_Z`` standard errors, on coordinates
#: whose std is above ``WHITE_FLOOR`` times the largest (a noise-free coordinate's residual is the
#: signal's, which the diagnostic is not about).
WHITE_REL, WHITE_Z, WHITE_FLOOR = 0.02, 4.0, 1e-3


class WhiteNoiseWarning(UserWarning):
    """The white-noise assumption of :func:`estimate_noise` looks violated (coloured noise, or a
    signal not smooth at the sampling rate): the estimate is biased."""


@dataclass(frozen=True, eq=False)
class EstimatedNoise:
    """An estimated noise model: usable wherever a noise model is (``NoiseSensitivity``,
    ``DeconvolvedEDMDc``, ``add_noise``), with the estimate's uncertainty and diagnostics.

    Attributes
    ----------
    model : GaussianNoise or UniformNoise, the given mean and the estimated std, of the shape
        assumed (a zero-mean uniform of std ``s`` spans ``+- sqrt(3) s``).
    std, variance : ndarray (nx,), the estimate (order ``order`` differences).
    std_error : ndarray (nx,), each std's standard error (white noise of the assumed shape).
    relative_std_error : float, ``std_error / std`` (the same for every coordinate: it depends on
        the number of differences and the shape only); the default ``noise_tolerance`` of
        ``NoiseSensitivity``.
    variance_next_order : ndarray (nx,), the estimate from differences of order ``order + 1``.
    discrepancy : ndarray (nx,), ``variance / variance_next_order - 1``: near zero under white
        noise; positive where the signal leaks into the differences (too coarse sampling);
        either sign under coloured noise. ``discrepancy_error`` is its standard error.
    lag_correlation : ndarray (nx,), the lag-1 autocorrelation of the residual differences:
        ``lag_correlation_white = -k / (k + 1)`` under white noise, standard error
        ``lag_correlation_error``; coloured noise or a leaking signal moves it.
    white : ndarray of bool (nx,), False where the diagnostic rejects white noise (and
        :class:`WhiteNoiseWarning` was issued).
    order, shape, n_differences, n_trajectories, n_short (trajectories too short, skipped).
    """

    model: GaussianNoise | UniformNoise
    std: np.ndarray
    variance: np.ndarray
    std_error: np.ndarray
    relative_std_error: float
    variance_next_order: np.ndarray
    discrepancy: np.ndarray
    discrepancy_error: float
    lag_correlation: np.ndarray
    lag_correlation_white: float
    lag_correlation_error: float
    white: np.ndarray
    order: int
    shape: str
    n_differences: int
    n_trajectories: int
    n_short: int

    @classmethod
    def _of(cls, e: _core.NoiseEstimate, warn: bool = True) -> EstimatedNoise:
        std = e.std
        model: GaussianNoise | UniformNoise
        if e.shape == "gaussian":
            model = GaussianNoise(e.noise.mean, std)
        else:
            h = np.sqrt(3.0) * std
            model = UniformNoise(e.noise.mean - h, e.noise.mean + h)
        suspect = e.suspect(WHITE_Z, WHITE_REL, WHITE_FLOOR)
        white = np.ones(std.size, dtype=bool)
        white[suspect] = False
        out = cls(
            model=model,
            std=std,
            variance=e.variance,
            std_error=e.std_error,
            relative_std_error=float(e.relative_std_error),
            variance_next_order=e.variance_next_order,
            discrepancy=e.discrepancy,
            discrepancy_error=float(e.discrepancy_error),
            lag_correlation=e.lag_correlation,
            lag_correlation_white=float(e.lag_correlation_white),
            lag_correlation_error=float(e.lag_correlation_error),
            white=white,
            order=int(e.order),
            shape=e.shape,
            n_differences=int(e.n_differences),
            n_trajectories=int(e.n_trajectories),
            n_short=int(e.n_short),
        )
        if warn and suspect:
            se, lag = 100 * e.discrepancy_error, e.lag_correlation
            parts = ", ".join(
                f"column {i}: orders {e.order} and {e.order + 1} differ by "
                f"{100 * e.discrepancy[i]:+.1f} % (+- {se:.1f} %), lag-1 autocorrelation "
                f"{lag[i]:.3f} (white: {e.lag_correlation_white:.3f} +- "
                f"{e.lag_correlation_error:.3f})"
                for i in suspect
            )
            warnings.warn(
                f"the noise does not look white ({parts}): the noise is correlated from "
                "snapshot to snapshot, or the sampling is too coarse for the signal; the "
                "estimated variance is biased",
                WhiteNoiseWarning,
                stacklevel=3,
            )
        return out

    # -- the noise-model protocol (delegated) --------------------------------------------------
    @property
    def nx(self) -> int:
        return self.model.nx

    @property
    def mean(self) -> np.ndarray:
        return self.model.mean

    @property
    def covariance(self) -> np.ndarray:
        return self.model.covariance

    @property
    def core(self) -> _core.NoiseModelCore:
        return self.model.core

    def sample(
        self, shape_or_n: int | Sequence[int], rng: np.random.Generator | int | None = None
    ) -> np.ndarray:
        """Draws of :attr:`model`."""
        return self.model.sample(shape_or_n, rng)

    def expand(self, nx: int) -> GaussianNoise | UniformNoise:
        """:attr:`model` on ``nx`` states."""
        return self.model.expand(nx)


def _mean(mean, nx: int) -> np.ndarray:
    m = np.atleast_1d(as_real_array(mean, "mean"))
    # A scalar applies to every state; other lengths are checked by the core.
    return np.full(nx, m[0]) if m.shape == (1,) else m


class NoiseAccumulator:
    """Chunk-and-merge (or distributed) noise estimation: ``acc = NoiseAccumulator(nx, nu)``;
    ``acc.add(X, U)`` (whole trajectories: a chunk boundary is a trajectory boundary);
    ``acc.merge(other)``; ``noise = acc.estimate()``. Accumulators pickle.

    Parameters
    ----------
    nx, nu : int, states and inputs.
    order : int, default 3, the difference order ``k``.
    """

    def __init__(self, nx: int, nu: int = 0, order: int = 3):
        self._acc = _core.NoiseEstimateAccumulator(
            check_count(nx, "nx", 1, 2**31), check_count(nu, "nu", 0, 2**31), order
        )

    def add(self, X, U=None) -> NoiseAccumulator:
        """Adds the trajectories ``X`` (T, nx) and ``U`` (T, nu), or lists of them."""
        xs, us = trajectories(X, U)
        self._acc.accumulate(xs, us)
        return self

    def merge(self, other: NoiseAccumulator) -> NoiseAccumulator:
        if not isinstance(other, NoiseAccumulator):
            raise TypeError(f"can only merge a NoiseAccumulator, got {type(other).__name__}")
        self._acc.merge(other._acc)
        return self

    @property
    def n_differences(self) -> int:
        return self._acc.n_differences

    def estimate(self, mean=0.0, shape: str = "gaussian") -> EstimatedNoise:
        """The estimate (see :func:`estimate_noise`)."""
        if not isinstance(shape, str):
            raise TypeError(f"shape must be 'gaussian' or 'uniform', got {shape!r}")
        return EstimatedNoise._of(self._acc.estimate(_mean(mean, self._acc.nx), shape))


def estimate_noise(
    X, U=None, *, mean=0.0, shape: str = "gaussian", order: int = 3
) -> EstimatedNoise:
    """Each state coordinate's measurement-noise variance from noisy trajectories.

    Parameters
    ----------
    X : array_like (T, nx), or a list of them (trajectories, never differenced across).
    U : array_like (T, nu), a list of them, or None: the inputs (exact), one row per state row;
        the part of the differences they drive is regressed out.
    mean : float or array_like (nx,), default 0.0
        The noise mean, which the data cannot reveal (a constant offset looks like the signal):
        give it if known (e.g. ``c |x0| / 2`` for the paper's ``U[0, c |x0|]``).
    shape : "gaussian" (default) or "uniform"
        The family of the returned model, and the fourth moment behind the standard errors.
    order : int, default 3, the difference order ``k`` (the diagnostic also uses ``k + 1``).
        Trajectories shorter than ``order + 2`` snapshots are skipped.

    Returns
    -------
    EstimatedNoise
        A noise model with ``std``, ``std_error``, and the white-noise diagnostic
        (``discrepancy``, ``white``); warns (:class:`WhiteNoiseWarning`) where the noise does
        not look white or the sampling too coarse. A noise-free coordinate comes out near zero.

    The estimate assumes additive noise independent across snapshots, inputs measured exactly,
    and an input effect that is roughly constant over the data (it is regressed out linearly).
    One pass, ``O(M (k nu)^2)``.
    """
    xs, us = trajectories(X, U)
    acc = NoiseAccumulator(xs[0].shape[1], us[0].shape[1], order)
    acc._acc.accumulate(xs, us)
    if not isinstance(shape, str):
        raise TypeError(f"shape must be 'gaussian' or 'uniform', got {shape!r}")
    return EstimatedNoise._of(acc._acc.estimate(_mean(mean, xs[0].shape[1]), shape))
