"""EDMDc fitted directly on noisy data with a known noise model: the deconvolved (corrected-score)
estimator of method.md's last section. ``G`` and ``A`` are replaced by unbiased estimates of the
clean moments, so ``K = pinv(G_dec) A_dec`` is consistent for the clean operator."""

from __future__ import annotations

import copy
import warnings

from . import _core
from ._validation import check_count, check_flag, trajectories
from .dictionary import CustomDictionary
from .edmd import DEFAULT_DICTIONARY, EDMDc, _dictionary, _regularization
from .noise import core_noise
from .noise_estimate import estimate_noise


class DeconvolutionWarning(UserWarning):
    """The deconvolved estimator is not available for this dictionary and noise model (the
    message says why; the second-order mean was used instead), or its fit is unreliable (an
    indefinite ``G_dec``)."""


class DeconvolvedEDMDc(EDMDc):
    """The clean Koopman model from noisy training states (and inputs, with ``on_inputs``).

    Parameters
    ----------
    dictionary : Dictionary, default Polynomial(degree=3)
        A built-in dictionary for which unbiased estimators exist: Polynomial, Trigonometric
        (where the noise's characteristic function is not near zero), Gaussian RadialBasis under
        Gaussian noise, and Concat of those; otherwise ``fit`` raises ``UnsupportedError`` naming
        the feature and the condition.
    noise : UniformNoise | GaussianNoise | SampledNoise | EstimatedNoise, or "estimate"
        The noise on the training states, independent across snapshots and across coordinates.
        ``"estimate"``: ``estimate_noise(X, U)`` of the training data at ``fit`` (zero mean,
        Gaussian shape; the mean is not identifiable from the data), kept as ``noise_``.
    rcond, alpha : as for ``EDMDc`` (applied to the positive part of ``G_dec``).
    n_blocks : int, default 20
        Contiguous blocks of pairs of the jackknife (1: none).
    on_inputs : bool, default False
        The noise model covers ``[x, u]``: the inputs were measured with noise too.

    Attributes
    ----------
    koopman_operator_, gram_, cross_ : ndarray (Q, Q)
        As for ``EDMDc``, here ``K_deconvolved``, ``G_dec`` and ``A_dec``; the other fitted
        attributes of ``EDMDc`` too.
    deconvolution_ : object
        The fit's details.
    n_dropped_eigenvalues_ : int
        Non-positive eigenvalues of ``G_dec`` dropped.
    noise_ : noise model
        The noise model used (the estimate for ``noise="estimate"``).
    jackknife_koopman_ : ndarray (J, Q, Q)
        The leave-one-block-out operators.
    block_pairs_ : ndarray (J,)
        Pairs per jackknife block.

    Notes
    -----
    A model fitted on the same noisy data gives its estimated error and band with
    ``NoiseSensitivity(noisy_model, noise, deconvolved=this)``.
    """

    def __init__(
        self,
        dictionary=DEFAULT_DICTIONARY,
        noise=None,
        rcond: float = 1e-12,
        alpha=None,
        n_blocks: int = 20,
        on_inputs: bool = False,
    ):
        super().__init__(dictionary, rcond, alpha)
        self.noise = noise
        self.n_blocks = n_blocks
        self.on_inputs = on_inputs

    def fit(self, X, U=None) -> DeconvolvedEDMDc:
        reg = _regularization(self.rcond, self.alpha)
        d = _dictionary(self.dictionary)
        if isinstance(d, CustomDictionary):
            raise _core.UnsupportedError(
                "a CustomDictionary reveals no structure, so no unbiased estimator of its features "
                "exists; use a built-in dictionary or EDMDc with NoiseSensitivity"
            )
        n_blocks = check_count(self.n_blocks, "n_blocks")
        xs, us = trajectories(X, U)
        nx, nu = xs[0].shape[1], us[0].shape[1]
        on_inputs = check_flag(self.on_inputs, "on_inputs")
        given = self.noise
        if isinstance(self.noise, str):
            if self.noise != "estimate":
                raise _core.KoopfastError(
                    f"noise must be a noise model or 'estimate', got {self.noise!r}"
                )
            if on_inputs:
                raise _core.KoopfastError(
                    "noise='estimate' estimates the noise on the states only: give a noise "
                    "model to use on_inputs=True"
                )
            given = estimate_noise(xs, us)
        noise = core_noise(given, nx + (nu if on_inputs else 0))
        built = d.build(nx + nu)
        model, details = _core.fit_deconvolved(built, xs, us, noise, n_blocks, **reg)
        self._set_model(model, built)
        self._set_details(details)
        self.noise_ = given
        return self

    def _set_details(self, details: _core.Deconvolution) -> None:
        self.deconvolution_ = details
        if details.note is not None:
            warnings.warn(details.note, DeconvolutionWarning, stacklevel=3)

    @property
    def n_dropped_eigenvalues_(self) -> int:
        """Non-positive eigenvalues of ``G_dec`` dropped from its inverse."""
        self._m()
        return self.deconvolution_.n_dropped

    @property
    def jackknife_koopman_(self):
        """The leave-one-block-out operators ``K_dec^(-j)`` (J, Q, Q)."""
        self._m()
        return self.deconvolution_.jackknife

    @property
    def block_pairs_(self):
        """Snapshot pairs per jackknife block (J,)."""
        self._m()
        return self.deconvolution_.block_pairs


class DeconvolvedAccumulator:
    """Chunk-and-merge (or distributed) deconvolved fitting, like ``GramAccumulator``:
    ``acc = DeconvolvedAccumulator(DeconvolvedEDMDc(dict, noise), nx, nu)``; ``acc.add(X, U)``;
    ``acc.merge(other)``; ``model = acc.to_model()``. Each chunk splits its own pairs into the
    jackknife blocks; merging adds block ``j`` to block ``j``. Accumulators pickle."""

    def __init__(self, template: DeconvolvedEDMDc, nx: int, nu: int):
        if not isinstance(template, DeconvolvedEDMDc):
            raise TypeError(f"template must be a DeconvolvedEDMDc, got {type(template).__name__}")
        # The template's parameters as they are now: a later set_params on it changes nothing.
        self.template = copy.deepcopy(template)
        d = _dictionary(template.dictionary)
        if isinstance(d, CustomDictionary):
            raise _core.UnsupportedError("deconvolved fitting needs a built-in dictionary")
        self._reg = _regularization(template.rcond, template.alpha)
        nx, nu = check_count(nx, "nx", 1, 2**31), check_count(nu, "nu", 0, 2**31)
        on_inputs = check_flag(template.on_inputs, "on_inputs")
        if isinstance(template.noise, str):
            raise _core.KoopfastError(
                "a DeconvolvedAccumulator needs the noise before the first chunk: estimate it "
                "with a NoiseAccumulator over the same chunks first, and give its estimate()"
            )
        noise = core_noise(template.noise, nx + (nu if on_inputs else 0))
        n_blocks = check_count(template.n_blocks, "n_blocks")
        self._acc = _core.DeconvolvedAccumulatorCore(d.build(nx + nu), noise, nx, nu, n_blocks)

    def add(self, X, U=None) -> DeconvolvedAccumulator:
        xs, us = trajectories(X, U)
        self._acc.accumulate(xs, us)
        return self

    def merge(self, other: DeconvolvedAccumulator) -> DeconvolvedAccumulator:
        if not isinstance(other, DeconvolvedAccumulator):
            raise TypeError(f"can only merge a DeconvolvedAccumulator, got {type(other).__name__}")
        self._acc.merge(other._acc)
        return self

    @property
    def n_pairs(self) -> int:
        return self._acc.n_pairs

    def to_model(self, X=None, U=None) -> DeconvolvedEDMDc:
        """The fitted deconvolved model; ``X``, ``U`` (the chunks' union) are kept on it."""
        xs, us = trajectories(X, U) if X is not None else (None, None)
        model, details = self._acc.to_model(**self._reg, xs=xs, us=us)
        m = DeconvolvedEDMDc(**self.template.get_params(deep=False))
        m._set_model(model, model.dictionary)
        m._set_details(details)
        m.noise_ = self.template.noise
        return m
