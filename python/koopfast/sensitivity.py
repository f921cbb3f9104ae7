"""How noise in the training data perturbs the Koopman operator, its spectrum and its
predictions (paper Sec. III, corrected as in method.md; the deconvolved estimator of method.md's
last section), and the per-step online estimator. The math lives in the Rust core; this module
coerces argument types and turns the core's notes into warnings."""

from __future__ import annotations

import copy
import warnings

import numpy as np

from . import _core
from ._validation import as_matrix, check_count, check_flag, check_fraction, real_number
from .deconvolution import DeconvolutionWarning, DeconvolvedEDMDc
from .edmd import EDMDc
from .noise import core_noise


class ModalFallbackWarning(UserWarning):
    """The modal formulas were replaced by the exact direct ones (near-repeated eigenvalues), or
    a truncation to ``n_modes`` separates near-equal eigenvalues (the truncated error is then
    dominated by their gap)."""


class RankChangeWarning(UserWarning):
    """The perturbation changes the numerical rank of ``G``: the first-order formula breaks down."""


def _check_word(value, name: str, accepted: tuple[str, ...]) -> None:
    """A string option; its accepted values are checked by the core."""
    if not isinstance(value, str):
        raise TypeError(f"{name} must be one of {', '.join(map(repr, accepted))}, got {value!r}")


def _fitted_with_data(model: EDMDc) -> _core.FittedModel:
    if not isinstance(model, EDMDc):
        raise TypeError(f"model must be a fitted koopfast EDMDc, got {type(model).__name__}")
    m = model._m()
    if not m.has_training_data:
        raise _core.KoopfastError(
            "the model keeps no training trajectories: fit it with fit(X, U), or give them to "
            "GramAccumulator.to_model(X, U)"
        )
    return m


def _seed(random_state) -> int:
    if isinstance(random_state, np.random.Generator):
        return int(random_state.integers(0, 2**63, dtype=np.int64))
    if random_state is not None and not isinstance(
        random_state, (int, np.integer, np.random.SeedSequence)
    ):
        raise TypeError(
            "random_state must be None, an integer, a SeedSequence or a numpy Generator, "
            f"got {random_state!r}"
        )
    if isinstance(random_state, (int, np.integer)) and random_state < 0:
        raise _core.KoopfastError(f"random_state must be >= 0, got {random_state!r}")
    ss = (
        random_state
        if isinstance(random_state, np.random.SeedSequence)
        else np.random.SeedSequence(random_state)
    )
    return int(ss.generate_state(1, np.uint64)[0])


def _warn_rank(rank: int, perturbed: int | None) -> None:
    if perturbed is not None and perturbed != rank:
        warnings.warn(
            f"the perturbation changes the numerical rank of G from {rank} to {perturbed}: the "
            "first-order estimate is not reliable",
            RankChangeWarning,
            stacklevel=3,
        )


def _note(note: str | None) -> None:
    if note:
        warnings.warn(note, ModalFallbackWarning, stacklevel=3)


def delta_koopman(model: EDMDc, dX, dU=None) -> np.ndarray:
    """First-order change ``dK`` (Q, Q) of ``model``'s Koopman operator when its training states
    move by ``dX`` (the shape of the training states: an array, or a list per trajectory) and,
    if given, its training inputs by ``dU`` (otherwise the inputs are exact).

    Golub-Pereyra derivative of the pseudo-inverse, one streaming pass, ``O(M Q^2 + Q^3)``.
    """
    m = _fitted_with_data(model)
    xs, us = m.training_data()

    def per_trajectory(d, name, ncols, like):
        ds = list(d) if isinstance(d, (list, tuple)) else [d]
        if len(ds) != len(like):
            raise _core.ShapeError(
                f"{name} needs one array per training trajectory: got {len(ds)}, "
                f"the model has {len(like)}"
            )
        ds = [as_matrix(a, f"{name}[{k}]", ncols=ncols) for k, a in enumerate(ds)]
        for k, (a, x) in enumerate(zip(ds, like, strict=True)):
            if a.shape != x.shape:
                raise _core.ShapeError(
                    f"{name}[{k}] must have the shape {x.shape} of the training data, got {a.shape}"
                )
        return ds

    dxs = per_trajectory(dX, "dX", m.nx, xs)
    if dU is not None:
        dus = per_trajectory(dU, "dU", m.nu, us)
        dxs = [np.ascontiguousarray(np.hstack([a, b])) for a, b in zip(dxs, dus, strict=True)]
    res = m.delta_koopman(dxs)
    _warn_rank(res.rank, res.perturbed_rank)
    return res.delta_koopman


def _noise_or_estimate(noise, m: _core.FittedModel, on_inputs: bool):
    """``noise``, or for ``"estimate"`` the noise estimated from the model's training data."""
    if isinstance(noise, str):
        if noise != "estimate":
            raise _core.KoopfastError(f"noise must be a noise model or 'estimate', got {noise!r}")
        if on_inputs:
            raise _core.KoopfastError(
                "noise='estimate' estimates the noise on the states only (the inputs are its "
                "regressors): give a noise model to use on_inputs=True"
            )
        from .noise_estimate import estimate_noise

        xs, us = m.training_data()
        return estimate_noise(xs, us)
    return noise


def _tolerance(noise_tolerance, noise) -> float:
    """The relative standard uncertainty of the noise scale: as given, or for an estimated
    noise its own relative standard error, else 0."""
    if noise_tolerance is None:
        from .noise_estimate import EstimatedNoise

        return noise.relative_std_error if isinstance(noise, EstimatedNoise) else 0.0
    tol = check_fraction(noise_tolerance, "noise_tolerance")
    return tol


class NoiseSensitivity:
    """Noise sensitivity of a fitted model, computed on its own (noisy) training data.

    Parameters
    ----------
    model : EDMDc, fitted (keeps its training trajectories).
    noise : UniformNoise | GaussianNoise | SampledNoise | EstimatedNoise, or "estimate"
        The noise on the training states (independent across snapshots; across coordinates too
        for the deconvolved estimator). ``"estimate"``: ``estimate_noise`` of the model's
        training data (zero mean, Gaussian shape; call ``estimate_noise`` yourself to give the
        mean or the shape).
    estimator : "deconvolved" (default), "second_order" or "first_order"
        ``"deconvolved"``: ``K_fitted - K_deconvolved``, where ``K_deconvolved`` is fitted on
        unbiased estimates of the clean Gram moments (method.md, last section): consistent, with
        no truncated series; where no unbiased estimator exists for the dictionary and noise
        (thin-plate RBF, a user dictionary, a characteristic function near zero, ...) it warns
        (``DeconvolutionWarning``, naming the reason) and uses the second-order mean.
        ``"second_order"``: ``E[dK]`` from the noise mean and covariance to second order.
        ``"first_order"``: from the noise mean only (the paper's practical form).
    n_samples : int, zero-mean noise draws whose first-order responses give the expansions' band.
    n_blocks : int, contiguous blocks of pairs of the deconvolved estimator's jackknife band.
    random_state : int, SeedSequence, Generator or None, seed of the draws.
    gap_tol : float, eigenvalues closer than ``gap_tol * max(1, max|lambda|)`` count as repeated.
    on_inputs : bool, default False. If True the noise model covers ``[x, u]`` (nx + nu entries):
        the training inputs were measured with noise too.
    deconvolved : DeconvolvedEDMDc or None
        A deconvolved model already fitted on the same training data (e.g. merged from chunks
        with ``DeconvolvedAccumulator``): its operator and jackknife are used instead of a new
        deconvolved fit (``estimator`` must then be "deconvolved").
    noise_tolerance : float or None
        The relative standard uncertainty of the noise's scale (0.1: the noise's size is known
        to about 10 %). The band (``prediction_std``, the online estimator's std) then also
        holds ``noise_tolerance * Psi(z) dD/dlog(scale)``, the first-order change of the
        estimated error with the noise scale (a central difference of two refits at
        ``1 +- 5 %`` of the scale, same estimator). None: an estimated noise's own
        ``relative_std_error``, otherwise 0.

    Attributes
    ----------
    estimator_ : str
        The estimator used.
    fallback_reason_ : str or None
        Why it differs from ``estimator``, or None.
    delta_koopman_ : ndarray (Q, Q)
        The estimated ``K_fitted - K_clean``.
    clean_koopman_ : ndarray (Q, Q)
        The estimate of the clean operator (``K_deconvolved`` for the deconvolved estimator).
    ensemble_ : ndarray (S, Q, nz)
        The band's members ``D_s``; the std at ``z`` is the root mean square of ``Psi(z) D_s``
        (first-order draws, or the scaled jackknife members).
    band_ : str
        "ensemble", "jackknife" or "none".
    delta_eigenvalues_, delta_eigenvectors_, delta_left_eigenvectors_ : ndarray or None
        (Q,), (Q, Q), (Q, Q): factored eigen-sensitivities to ``delta_koopman_`` (None with
        near-repeated eigenvalues).
    perturbed_rank_ : int
        Rank of the perturbed Gram matrix (expansions).
    n_dropped_ : int
        Non-positive eigenvalues of the deconvolved Gram matrix dropped.

    noise_ : noise model
        The noise model used (the estimate for ``noise="estimate"``).
    noise_tolerance_ : float
        The relative uncertainty of the noise scale carried into the band.

    Notes
    -----
    Sign convention everywhere: ``prediction(K_fitted) - prediction(K_clean)``.
    """

    def __init__(
        self,
        model: EDMDc,
        noise,
        estimator: str = "deconvolved",
        n_samples: int = 32,
        n_blocks: int = 20,
        random_state=None,
        gap_tol: float = 1e-8,
        on_inputs: bool = False,
        deconvolved=None,
        noise_tolerance: float | None = None,
    ):
        m = _fitted_with_data(model)
        if not isinstance(estimator, str):
            raise TypeError(f"estimator must be a string, got {estimator!r}")
        estimator = _core.estimator_name(estimator)  # the core's one rule, before any data pass
        self.model, self.noise, self.estimator = model, noise, estimator
        # Types here; ranges in the core (SensitivityOptions::validate).
        self.n_samples = check_count(n_samples, "n_samples")
        self.n_blocks = check_count(n_blocks, "n_blocks")
        self.gap_tol = real_number(gap_tol, "gap_tol")
        self.random_state, self.on_inputs = random_state, check_flag(on_inputs, "on_inputs")
        self.noise_tolerance = noise_tolerance
        self.noise_ = _noise_or_estimate(noise, m, self.on_inputs)
        noise_core = core_noise(self.noise_, m.nx + (m.nu if self.on_inputs else 0))
        if deconvolved is not None:
            if not isinstance(deconvolved, DeconvolvedEDMDc) or estimator != "deconvolved":
                raise TypeError(
                    "deconvolved must be a fitted DeconvolvedEDMDc (with estimator='deconvolved'),"
                    f" got {type(deconvolved).__name__}"
                )
            deconvolved._m()
            self.core_ = _core.NoiseSensitivityCore.of_deconvolution(
                m, deconvolved.deconvolution_, noise_core, self.gap_tol
            )
        else:
            self.core_ = _core.NoiseSensitivityCore.of_model(
                m,
                noise_core,
                estimator,
                self.n_samples,
                _seed(random_state),
                self.n_blocks,
                self.gap_tol,
            )
        for what in ("delta_koopman", "clean_koopman", "ensemble"):
            if not np.all(np.isfinite(getattr(self.core_, what))):
                raise _core.NonFiniteError(
                    f"the {self.core_.estimator} estimate has NaN or infinite values in {what}_ "
                    "(training data or noise too large for float64?)"
                )
        if self.core_.fallback_reason is not None:
            warnings.warn(
                f"the {estimator} estimator is not available: {self.core_.fallback_reason}; "
                f"using {self.core_.estimator}",
                DeconvolutionWarning,
                stacklevel=2,
            )
        dec = self.core_.deconvolution
        if deconvolved is None and dec is not None and dec.note is not None:
            warnings.warn(dec.note, DeconvolutionWarning, stacklevel=2)
        _warn_rank(m.rank, self.core_.perturbed_rank)
        self.noise_tolerance_ = _tolerance(noise_tolerance, self.noise_)
        self._untolerated = self.core_
        if self.noise_tolerance_ > 0:
            self.core_ = self.core_.with_noise_tolerance(noise_core, self.noise_tolerance_)

    def with_noise_tolerance(self, noise_tolerance: float) -> NoiseSensitivity:
        """This estimate with another ``noise_tolerance`` (the band widened from the untolerated
        one; the estimate itself is reused, only the two refits of the derivative are made)."""
        tol = check_fraction(noise_tolerance, "noise_tolerance")
        out = copy.copy(self)
        out.noise_tolerance = noise_tolerance
        out.noise_tolerance_ = tol
        m = self.model._m()
        noise_core = core_noise(self.noise_, m.nx + (m.nu if self.on_inputs else 0))
        base = self._untolerated
        out.core_ = base.with_noise_tolerance(noise_core, tol) if tol > 0 else base
        return out

    # -- the estimate --------------------------------------------------------------------------
    @property
    def estimator_(self) -> str:
        return self.core_.estimator

    @property
    def fallback_reason_(self) -> str | None:
        return self.core_.fallback_reason

    @property
    def delta_koopman_(self) -> np.ndarray:
        return self.core_.delta_koopman

    @property
    def clean_koopman_(self) -> np.ndarray:
        return self.core_.clean_koopman

    @property
    def delta_gram_(self) -> np.ndarray | None:
        return self.core_.delta_gram

    @property
    def delta_cross_(self) -> np.ndarray | None:
        return self.core_.delta_cross

    @property
    def perturbed_rank_(self) -> int | None:
        return self.core_.perturbed_rank

    @property
    def n_dropped_(self) -> int:
        return self.core_.n_dropped

    @property
    def ensemble_(self) -> np.ndarray:
        return self.core_.ensemble

    @property
    def band_(self) -> str:
        return self.core_.band

    @property
    def deconvolution_(self) -> _core.Deconvolution | None:
        """The deconvolved fit's details (``G_dec``, ``A_dec``, jackknife operators), or None."""
        return self.core_.deconvolution

    # -- spectrum ------------------------------------------------------------------------------
    def _eigen(self):
        # The core computes the eigen-sensitivities once and keeps them.
        try:
            return self.core_.eigen()
        except _core.NearRepeatedEigenvaluesError as e:
            warnings.warn(str(e), ModalFallbackWarning, stacklevel=3)
            return None

    @property
    def delta_eigenvalues_(self):
        e = self._eigen()
        return None if e is None else e.delta_eigenvalues

    @property
    def delta_eigenvectors_(self):
        e = self._eigen()
        return None if e is None else e.delta_eigenvectors

    @property
    def delta_left_eigenvectors_(self):
        e = self._eigen()
        return None if e is None else e.delta_left_eigenvectors

    def spectral_margin(self) -> dict:
        """Eigenvalue moduli before and after the estimated shift, and which modes the noise moves
        across the unit circle (first order): dict of arrays (Q,)."""
        lam = self.model.eigenvalues_
        d = self.delta_eigenvalues_
        if d is None:
            raise _core.NearRepeatedEigenvaluesError("eigenvalue sensitivities are undefined here")
        clean = np.abs(lam - d)
        return {
            "fitted": np.abs(lam),
            "clean_estimate": clean,
            "crosses_unit_circle": (np.abs(lam) > 1) != (clean > 1),
        }

    def eigen_tensors(self, max_q: int = 24):
        """The paper's per-element tensors ``c_lambda`` (Q,Q,Q), ``c_xi`` and ``c_w`` (Q,Q,Q,Q),
        indexed [q, a, b(, r)]. Q^4 numbers: for small Q and inspection only."""
        max_q = check_count(max_q, "max_q", 1, 256)
        if self.model.n_features_ > max_q:
            raise _core.KoopfastError(
                f"the per-element tensors hold Q^4 numbers: refused for Q = "
                f"{self.model.n_features_} > max_q = {max_q}"
            )
        return self.model._m().paper_tensors(max_q)

    # -- prediction error ----------------------------------------------------------------------
    @staticmethod
    def _options(method, n_modes, horizon) -> tuple:
        _check_word(method, "method", ("direct", "modal"))
        if n_modes is not None:
            n_modes = check_count(n_modes, "n_modes", 0, 2**31)
        return method, n_modes, check_count(horizon, "horizon", 1, 2**63 - 1)

    def error_matrix(
        self, method: str = "direct", n_modes: int | None = None, horizon: int = 1
    ) -> np.ndarray:
        """``D`` (Q, nz) with ``error(z) = Psi(z) D``.

        ``method="direct"``: ``dK B`` (``d(K^n) B`` by the exact power sum for ``horizon=n``).
        ``method="modal"``: through the eigen-sensitivities (paper eqs. first_term/pred_error);
        ``n_modes`` keeps the dominant modes (rounded up to complete a conjugate pair);
        ``horizon=n`` uses the divided-difference formula. With near-repeated eigenvalues the modal
        path falls back to the direct one with a warning (all modes) or refuses (truncated).
        """
        d, note = self.core_.error_matrix(*self._options(method, n_modes, horizon))
        if not np.all(np.isfinite(d)):
            # The modal formulas divide by eigenvalue gaps: a gap above gap_tol can still be tiny.
            raise _core.NumericalError(
                f"the {method} error matrix has NaN or infinite entries (eigenvalues closer than "
                f"the precision allows: raise gap_tol = {self.gap_tol!r}, or use "
                "method='direct'; or a horizon too long for this model)"
            )
        _note(note)
        return d

    def prediction_error(
        self, x, u=None, method: str = "direct", n_modes: int | None = None, horizon: int = 1
    ) -> np.ndarray:
        """Estimated error of the state prediction, ``pred(K_fitted) - pred(K_clean)``:
        (nx,) for one point, (n, nx) for a batch. See ``error_matrix`` for the options."""
        opts = self._options(method, n_modes, horizon)
        if self.model._custom:
            psi, single = self.model._user_features(x, u)
            err, note = self.core_.prediction_error_features(psi, *opts)
            err = err[0] if single else err
        else:
            err, note = self.core_.prediction_error(x, u, *opts)
        _note(note)
        return err

    def prediction_std(self, x, u=None) -> np.ndarray:
        """Per-point standard deviation of the one-step state error over the band's members."""
        if self.model._custom:
            psi, single = self.model._user_features(x, u)
            s = self.core_.prediction_std_features(psi)
            s = s[0] if single else s
        else:
            s = self.core_.prediction_std(x, u)
        # The core's root mean square squares the members' values, which overflows beyond ~1e154.
        if not np.all(np.isfinite(s)):
            raise _core.NonFiniteError(
                "prediction_std overflows at these points (x or u far outside the training data?)"
            )
        return s

    def corrected_model(self) -> EDMDc:
        """The fitted model with the estimated clean operator ``clean_koopman_``."""
        return self.model.with_koopman_operator(self.clean_koopman_)

    def online(
        self, outputs: str = "state", method: str = "direct", n_modes: int | None = None
    ) -> _core.OnlineEstimator:
        """The per-step estimator for control loops (everything else precomputed here):
        ``pred, err, std = est.step(x, u)``, also ``est.corrected(x, u)``, ``est.step_batch``.

        ``outputs="state"`` reports the nx state entries, ``"all"`` also the predicted input.
        One estimator may be called from many threads at once.
        """
        if self.model._custom:
            raise _core.KoopfastError("the online estimator needs a built-in (Rust) dictionary")
        _check_word(outputs, "outputs", ("state", "all"))
        est, note = self.core_.online(outputs, *self._options(method, n_modes, 1)[:2])
        _note(note)
        return est


#: The online estimator is the core's class itself (no Python layer on the per-step path).
OnlineEstimator = _core.OnlineEstimator
