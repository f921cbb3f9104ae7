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

import dataclasses
from collections.abc import Sequence
from typing import ClassVar, Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike

from . import _core
from ._validation import as_real_array

__all__ = [
    "NoiseModel",
    "UniformNoise",
    "GaussianNoise",
    "SampledNoise",
    "LaplaceNoise",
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


def _coerced(value: ArrayLike, name: str) -> np.ndarray:
    """A parameter as a float64 array (type coercion only: the core validates it)."""
    return np.array(as_real_array(value, name), dtype=np.float64)


def _sample_shape(shape_or_n: int | Sequence[int]) -> list[int]:
    if isinstance(shape_or_n, (int, np.integer)):
        return [int(shape_or_n)]
    return [int(s) for s in shape_or_n]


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


class _CoreNoise:
    """A noise model held by the core: built from the core's one description of it (its spec),
    which also pickles, fingerprints and samples it. Its parameters are read-only attributes
    (read from the spec); subclasses only name the kind and write the public signature."""

    __slots__ = ("core",)
    _kind: ClassVar[str]
    core: _core.NoiseModelCore

    def _build(self, **params: np.ndarray) -> None:
        object.__setattr__(self, "core", _core.NoiseModelCore.from_spec(self._kind, params))

    @classmethod
    def _from_core(cls, core: _core.NoiseModelCore):
        out = object.__new__(cls)
        object.__setattr__(out, "core", core)
        return out

    def __getattr__(self, name: str):
        if name != "core" and not name.startswith("__"):
            params = self.core.spec[1]
            if name in params:
                return params[name]
        raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")

    def __setattr__(self, name: str, value) -> None:
        raise dataclasses.FrozenInstanceError(f"cannot assign to field {name!r}")

    def __delattr__(self, name: str) -> None:
        raise dataclasses.FrozenInstanceError(f"cannot delete field {name!r}")

    def __reduce__(self):
        return (type(self)._from_core, (self.core,))

    def __repr__(self) -> str:
        params = ", ".join(f"{k}={v!r}" for k, v in self.core.spec[1].items())
        return f"{type(self).__name__}({params})"

    @property
    def nx(self) -> int:
        """Number of states."""
        return int(self.core.n)

    @property
    def mean(self) -> np.ndarray:
        """Noise mean ``E[dx]``, shape (nx,)."""
        return self.core.mean

    @property
    def covariance(self) -> np.ndarray:
        """Noise covariance ``Cov[dx]``, shape (nx, nx)."""
        return self.core.covariance

    @property
    def fingerprint(self) -> int:
        """The core's fingerprint of the kind and parameters (the same in every process)."""
        return int(self.core.fingerprint)

    def sample(
        self, shape_or_n: int | Sequence[int], rng: np.random.Generator | int | None = None
    ) -> np.ndarray:
        """Draw i.i.d. noise vectors (in the core).

        Parameters
        ----------
        shape_or_n : int or tuple of int
            Number of draws ``n`` (or a batch shape).
        rng : numpy.random.Generator or int or None
            Random generator or seed. The draws come from the core's counter-based stream
            keyed by one 64-bit integer taken from ``rng``: the same seed (or a generator in
            the same state) gives the same draws, and each call advances a generator once.

        Returns
        -------
        ndarray, shape (n, nx) or shape + (nx,)
        """
        shape = _sample_shape(shape_or_n)
        seed = int(as_rng(rng).integers(0, 2**64, dtype=np.uint64))
        return self.core.sample(shape, seed)

    def expand(self, nx: int):
        """Same model on ``nx`` states (only from ``nx == 1`` or the same ``nx``)."""
        return type(self)._from_core(self.core.expand(nx))


class UniformNoise(_CoreNoise):
    """Independent per-state uniform noise ``dx_i ~ U[low_i, high_i]``.

    Parameters
    ----------
    low, high : float or array_like, shape (nx,)
        Bounds per state; scalars broadcast against arrays. ``high >= low``
        elementwise (equal bounds give a constant offset).

    Attributes
    ----------
    low, high : ndarray, shape (nx,)
        The bounds (read-only).
    mean : ndarray, shape (nx,)
        ``(low + high) / 2``.
    covariance : ndarray, shape (nx, nx)
        ``diag((high - low)^2 / 12)``.
    """

    __slots__ = ()
    _kind = "uniform"

    def __init__(self, low: ArrayLike, high: ArrayLike):
        self._build(low=_coerced(low, "low"), high=_coerced(high, "high"))


class GaussianNoise(_CoreNoise):
    """Independent per-state Gaussian noise ``dx_i ~ N(mean_i, std_i^2)``.

    Parameters
    ----------
    mean : float or array_like, shape (nx,)
        Mean per state.
    std : float or array_like, shape (nx,)
        Standard deviation per state, ``>= 0``; broadcast against ``mean``.

    Attributes
    ----------
    std : ndarray, shape (nx,)
        The standard deviations (read-only).
    covariance : ndarray, shape (nx, nx)
        ``diag(std^2)``.
    """

    __slots__ = ()
    _kind = "gaussian"

    def __init__(self, mean: ArrayLike, std: ArrayLike):
        self._build(mean=_coerced(mean, "mean"), std=_coerced(std, "std"))


class LaplaceNoise(_CoreNoise):
    """Independent per-state Laplace noise (heavy-tailed sensor noise), density
    ``exp(-|dx_i - mean_i| / scale_i) / (2 scale_i)``.

    Its characteristic function ``exp(i k mean) / (1 + scale^2 k^2)`` has no zeros, so
    :class:`DeconvolvedEDMDc` covers it for polynomial and trigonometric dictionaries (Gaussian
    RBF features need Gaussian noise: the deconvolved fit refuses them, and the sensitivity
    falls back to the second-order expansion, as for uniform noise).

    Parameters
    ----------
    mean : float or array_like, shape (nx,)
        Mean per state.
    scale : float or array_like, shape (nx,)
        Scale ``b`` per state, ``> 0``; broadcast against ``mean``.

    Attributes
    ----------
    scale : ndarray, shape (nx,)
        The scales (read-only).
    covariance : ndarray, shape (nx, nx)
        ``diag(2 scale^2)``; the centered moments are ``E[e^n] = n! scale^n`` for even ``n``
        and 0 for odd ``n``.
    """

    __slots__ = ()
    _kind = "laplace"

    def __init__(self, mean: ArrayLike, scale: ArrayLike):
        self._build(mean=_coerced(mean, "mean"), scale=_coerced(scale, "scale"))


class SampledNoise(_CoreNoise):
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
    samples : ndarray, shape (S, nx)
        The samples (read-only).
    mean : ndarray, shape (nx,)
        Sample mean.
    covariance : ndarray, shape (nx, nx)
        Sample covariance normalized by ``S`` (the covariance of the empirical
        distribution, which is exactly what :meth:`sample` draws from).
    """

    __slots__ = ()
    _kind = "samples"

    def __init__(self, samples: ArrayLike):
        self._build(samples=_coerced(samples, "samples"))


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
    params = {"c": _coerced(c, "c"), "scale": _coerced(scale, "scale")}
    return UniformNoise._from_core(_core.NoiseModelCore.from_spec("paper_uniform", params))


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


def core_noise(noise, n: int) -> _core.NoiseModelCore:
    """The core noise model of a koopfast noise model on ``n`` noisy coordinates (a one-entry
    model is broadcast to all of them)."""
    from .noise_estimate import EstimatedNoise

    if isinstance(noise, EstimatedNoise):
        noise = noise.model
    if not isinstance(noise, _CoreNoise):
        raise TypeError(
            f"noise must be a koopfast.noise model ({', '.join(_MODELS)}), "
            f"got {type(noise).__name__}"
        )
    try:
        return noise.core.expand(n)
    except _core.ShapeError as e:
        raise _core.ShapeError(f"the noise model does not fit {n} noisy coordinates: {e}") from e


_MODELS = [name for name in __all__ if name.endswith("Noise")]
