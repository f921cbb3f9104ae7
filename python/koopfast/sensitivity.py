"""How noise in the training states perturbs the Koopman operator, its spectrum and its
predictions (paper Sec. III, corrected as in method.md), and the per-step online estimator."""

from __future__ import annotations

import warnings

import numpy as np

from . import _core
from ._validation import as_matrix, points
from .edmd import EDMDc
from .noise import GaussianNoise, SampledNoise, UniformNoise


class ModalFallbackWarning(UserWarning):
    """The modal formulas were replaced by the exact direct ones (near-repeated eigenvalues)."""


class RankChangeWarning(UserWarning):
    """The perturbation changes the numerical rank of ``G``: the first-order formula breaks down."""


def _fitted_with_data(model: EDMDc) -> None:
    model._check_fitted()
    if not getattr(model, "X_train_", None):
        raise _core.KoopfastError("the model keeps no training trajectories: fit it with fit(X, U)")


def _noise_args(noise, nx: int) -> tuple[str, np.ndarray, np.ndarray | None]:
    if hasattr(noise, "expand"):
        try:
            noise = noise.expand(nx)
        except ValueError as e:
            raise _core.ShapeError(
                f"the noise model does not fit {nx} noisy coordinates: {e}"
            ) from e
    if isinstance(noise, UniformNoise):
        return (
            "uniform",
            np.ascontiguousarray(noise.low, float),
            np.ascontiguousarray(noise.high, float),
        )
    if isinstance(noise, GaussianNoise):
        return (
            "gaussian",
            np.ascontiguousarray(noise.mean, float),
            np.ascontiguousarray(noise.std, float),
        )
    if isinstance(noise, SampledNoise):
        return "samples", np.ascontiguousarray(noise.samples, float), None
    raise TypeError(
        "noise must be a koopfast.noise model (UniformNoise, GaussianNoise, SampledNoise), "
        f"got {type(noise).__name__}"
    )


def _warn_rank(model: EDMDc, res: dict) -> None:
    if res["perturbed_rank"] != model.rank_:
        warnings.warn(
            f"the perturbation changes the numerical rank of G from {model.rank_} to "
            f"{res['perturbed_rank']}: the first-order estimate is not reliable",
            RankChangeWarning,
            stacklevel=3,
        )


def delta_koopman(model: EDMDc, dX, dU=None) -> np.ndarray:
    """First-order change ``dK`` (Q, Q) of ``model``'s Koopman operator when its training states
    move by ``dX`` (the shape of the training states: an array, or a list per trajectory) and,
    if given, its training inputs by ``dU`` (otherwise the inputs are exact).

    Golub-Pereyra derivative of the pseudo-inverse, one streaming pass, ``O(M Q^2 + Q^3)``.
    """
    _fitted_with_data(model)

    def per_trajectory(d, name, ncols, like):
        ds = list(d) if isinstance(d, (list, tuple)) else [d]
        if len(ds) != len(like):
            raise _core.ShapeError(
                f"{name} needs one array per training trajectory: got {len(ds)}, "
                f"the model has {len(like)}"
            )
        ds = [as_matrix(a, f"{name}[{k}]", ncols=ncols) for k, a in enumerate(ds)]
        for k, (a, x) in enumerate(zip(ds, like, strict=False)):
            if a.shape != x.shape:
                raise _core.ShapeError(
                    f"{name}[{k}] must have the shape {x.shape} of the training data, got {a.shape}"
                )
        return ds

    dxs = per_trajectory(dX, "dX", model.nx_, model.X_train_)
    if dU is not None:
        dus = per_trajectory(dU, "dU", model.nu_, model.U_train_)
        dxs = [np.ascontiguousarray(np.hstack([a, b])) for a, b in zip(dxs, dus, strict=False)]
    res = _core.delta_koopman(
        model._features(),
        model.X_train_,
        model.U_train_,
        model.gram_,
        model.cross_,
        dxs,
        **model._reg(),
    )
    _warn_rank(model, res)
    return res["delta_koopman"]


class NoiseSensitivity:
    """Noise sensitivity of a fitted model, computed on its own (noisy) training data.

    Parameters
    ----------
    model : EDMDc, fitted (keeps its training trajectories).
    noise : UniformNoise | GaussianNoise | SampledNoise, the noise on the training states.
    order : 1 or 2
        1: ``E[dK]`` from the noise mean (the paper's practical form); 2: adds the covariance and
        second-derivative terms (method.md), which explain most of the errors-in-variables bias.
    n_samples : int, zero-mean noise draws whose first-order responses give a per-step spread.
    random_state : int or None, seed of those draws.
    gap_tol : float, eigenvalues closer than ``gap_tol * max(1, max|lambda|)`` count as repeated.
    on_inputs : bool, default False. If True the noise model covers ``[x, u]`` (nx + nu entries):
        the training inputs were measured with noise too.

    Attributes
    ----------
    delta_koopman_ (Q, Q): the estimated ``K_fitted - K_clean``.
    ensemble_ (S, Q, nz): ``dK_s B`` for the draws.
    delta_eigenvalues_ (Q,), delta_eigenvectors_ (Q, Q), delta_left_eigenvectors_ (Q, Q): factored
    eigen-sensitivities to ``delta_koopman_`` (None with near-repeated eigenvalues).
    perturbed_rank_: rank of ``G + dG``.

    Sign convention everywhere: ``prediction(K_fitted) - prediction(K_clean)``.
    """

    def __init__(
        self,
        model: EDMDc,
        noise,
        order: int = 2,
        n_samples: int = 32,
        random_state=None,
        gap_tol: float = 1e-8,
        on_inputs: bool = False,
    ):
        _fitted_with_data(model)
        if order not in (1, 2):
            raise _core.KoopfastError(f"order must be 1 or 2, got {order!r}")
        if int(n_samples) != n_samples or n_samples < 0:
            raise _core.KoopfastError(f"n_samples must be a nonnegative integer, got {n_samples!r}")
        self.model, self.noise, self.order = model, noise, order
        self.n_samples, self.random_state, self.gap_tol = int(n_samples), random_state, gap_tol
        self.on_inputs = bool(on_inputs)
        kind, p1, p2 = _noise_args(noise, model.nx_ + (model.nu_ if on_inputs else 0))
        args = (
            model._features(),
            model.X_train_,
            model.U_train_,
            model.gram_,
            model.cross_,
            kind,
            p1,
            p2,
        )
        res = _core.noise_mean_delta_koopman(*args, order, **model._reg())
        _warn_rank(model, res)
        self.delta_koopman_ = res["delta_koopman"]
        self.delta_gram_, self.delta_cross_ = res["delta_gram"], res["delta_cross"]
        self.perturbed_rank_ = int(res["perturbed_rank"])
        seed = np.random.SeedSequence(random_state).generate_state(1, np.uint64)[0]
        self.ensemble_ = _core.noise_ensemble(*args, self.n_samples, int(seed), **model._reg())
        self._eig = None

    # -- spectrum ------------------------------------------------------------------------------
    def _eigen(self) -> dict | None:
        if self._eig is None:
            try:
                self._eig = _core.eigen_sensitivity(
                    self.model.koopman_operator_, self.delta_koopman_, self.gap_tol
                )
            except _core.NearRepeatedEigenvaluesError as e:
                warnings.warn(str(e), ModalFallbackWarning, stacklevel=3)
                self._eig = {}
        return self._eig or None

    @property
    def delta_eigenvalues_(self):
        e = self._eigen()
        return None if e is None else e["delta_eigenvalues"]

    @property
    def delta_eigenvectors_(self):
        e = self._eigen()
        return None if e is None else e["delta_eigenvectors"]

    @property
    def delta_left_eigenvectors_(self):
        e = self._eigen()
        return None if e is None else e["delta_left_eigenvectors"]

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
        return _core.paper_tensors(self.model.koopman_operator_, max_q)

    # -- prediction error ----------------------------------------------------------------------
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
        if method not in ("direct", "modal"):
            raise _core.KoopfastError(f"method must be 'direct' or 'modal', got {method!r}")
        if int(horizon) != horizon or horizon < 1:
            raise _core.KoopfastError(f"horizon must be a positive integer, got {horizon!r}")
        m = self.model
        k, dk, sel = m.koopman_operator_, self.delta_koopman_, [int(s) for s in m.selection_]
        q = m.n_features_
        if n_modes is not None and not (1 <= n_modes <= q):
            raise _core.KoopfastError(f"n_modes must be in 1..{q}, got {n_modes!r}")
        if method == "modal":
            try:
                if horizon > 1:
                    if n_modes is not None and n_modes < q:
                        raise _core.KoopfastError("n_modes with horizon > 1 is not supported")
                    return _core.horizon_error_matrix(k, dk, sel, int(horizon), True, self.gap_tol)
                kept = self._kept_modes(q if n_modes is None else n_modes)
                return _core.modal_error_matrix(k, dk, sel, kept, self.gap_tol)
            except _core.NearRepeatedEigenvaluesError as e:
                if n_modes is not None and n_modes < q:
                    raise
                warnings.warn(f"{e}; using the direct formula", ModalFallbackWarning, stacklevel=2)
        if horizon == 1:
            return np.ascontiguousarray(dk[:, sel])
        return _core.horizon_error_matrix(k, dk, sel, int(horizon), False, self.gap_tol)

    def _kept_modes(self, r: int) -> list[int]:
        lam = self.model.eigenvalues_
        kept = list(range(r))
        if r < len(lam) and abs(lam[r - 1].imag) > 0 and np.isclose(lam[r], np.conj(lam[r - 1])):
            kept.append(r)
        return kept

    def prediction_error(
        self, x, u=None, method: str = "direct", n_modes: int | None = None, horizon: int = 1
    ) -> np.ndarray:
        """Estimated error of the state prediction, ``pred(K_fitted) - pred(K_clean)``:
        (nx,) for one point, (n, nx) for a batch. See ``error_matrix`` for the options."""
        m = self.model
        z, single = points(x, u, m.nx_, m.nu_)
        psi = m.dictionary_.evaluate(z)["values"]
        err = psi @ self.error_matrix(method, n_modes, horizon)[:, : m.nx_]
        return err[0] if single else err

    def prediction_std(self, x, u=None) -> np.ndarray:
        """Per-step standard deviation of the one-step state error over the noise ensemble."""
        m = self.model
        z, single = points(x, u, m.nx_, m.nu_)
        psi = m.dictionary_.evaluate(z)["values"]
        if self.n_samples == 0:
            s = np.zeros((len(z), m.nx_))
        else:
            e = np.einsum("nq,sqk->snk", psi, self.ensemble_[:, :, : m.nx_])
            s = np.sqrt(np.mean(e**2, axis=0))
        return s[0] if single else s

    def corrected_model(self) -> EDMDc:
        """The fitted model with ``K - delta_koopman_`` (the estimate of the clean model)."""
        return self.model.with_koopman_operator(self.model.koopman_operator_ - self.delta_koopman_)

    def online(
        self, outputs: str = "state", method: str = "direct", n_modes: int | None = None
    ) -> OnlineEstimator:
        """The per-step estimator for control loops (everything else precomputed here).

        ``outputs="state"`` reports the nx state entries, ``"all"`` also the predicted input.
        """
        if outputs not in ("state", "all"):
            raise _core.KoopfastError(f"outputs must be 'state' or 'all', got {outputs!r}")
        m = self.model
        if m._custom:
            raise _core.KoopfastError("the online estimator needs a built-in (Rust) dictionary")
        sel = m.selection_
        f = np.ascontiguousarray(m.koopman_operator_[:, sel])
        d = np.ascontiguousarray(self.error_matrix(method, n_modes))
        n_out = m.nx_ if outputs == "state" else m.nx_ + m.nu_
        return OnlineEstimator(
            _core.OnlineEstimator(m.dictionary_, f, d, np.ascontiguousarray(self.ensemble_), n_out),
            m.nx_,
            m.nu_,
        )


class OnlineEstimator:
    """Per-step evaluation in Rust: ``pred, err, std = est.step(x, u)``.

    ``pred`` is the fitted model's one-step prediction, ``err`` its estimated error
    (``pred - err`` estimates the clean model's prediction), ``std`` the ensemble spread.
    """

    def __init__(self, core: _core.OnlineEstimator, nx: int, nu: int):
        self._core, self.nx, self.nu = core, nx, nu

    def step(self, x, u):
        """x (nx,), u (nu,) -> (pred, err, std), each (n_out,)."""
        return self._core.step(np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64))

    def corrected(self, x, u) -> np.ndarray:
        """The corrected one-step prediction ``Psi (K - dK) B``: (n_out,)."""
        return self._core.corrected(
            np.asarray(x, dtype=np.float64), np.asarray(u, dtype=np.float64)
        )

    def step_batch(self, X, U):
        """X (n, nx), U (n, nu) -> (pred, err, std), each (n, n_out)."""
        X = as_matrix(X, "X", ncols=self.nx)
        U = as_matrix(U, "U", ncols=self.nu)
        return self._core.step_batch(X, U)

    @property
    def n_samples(self) -> int:
        return self._core.n_samples
