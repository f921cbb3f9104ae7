"""EDMD with control (EDMDc), scikit-learn style."""

from __future__ import annotations

import warnings

import numpy as np

from . import _core
from ._validation import points, trajectories
from .dictionary import CustomDictionary, Dictionary, Polynomial


class RankWarning(UserWarning):
    """``G`` is rank-deficient: the pseudo-inverse dropped some directions."""


class EDMDc:
    """Koopman operator with control from snapshot data: ``K = pinv(G) A``.

    Parameters
    ----------
    dictionary : Dictionary, default Polynomial(degree=3)
        Observables ``Psi(z)`` of ``z = [x, u]``.
    rcond : float, default 1e-12
        Relative cutoff of the truncated pseudo-inverse of ``G``.
    alpha : float or None
        If given, Tikhonov regularization ``(G + alpha I)^-1 A`` instead of the pseudo-inverse.

    Fitted attributes
    -----------------
    koopman_operator_ (Q, Q), gram_ ``G`` (Q, Q), cross_ ``A`` (Q, Q), rank_, singular_values_ (Q,),
    n_pairs_ ``M``, n_features_ ``Q``, nx_, nu_, selection_ (nz,) (the columns of ``B``),
    eigenvalues_ (Q,), eigenvectors_ ``Xi`` (Q, Q), left_eigenvectors_ ``W* = inv(Xi)`` (Q, Q),
    modes_ ``W* B`` (Q, nz), X_train_ and U_train_ (lists of the training trajectories).
    """

    def __init__(
        self, dictionary: Dictionary | None = None, rcond: float = 1e-12, alpha: float | None = None
    ):
        self.dictionary = dictionary
        self.rcond = rcond
        self.alpha = alpha

    # -- fitting -------------------------------------------------------------------------------
    def fit(self, X, U=None) -> EDMDc:
        """Fits on ``X`` (T, nx) and ``U`` (T, nu), or lists of trajectories (pairs never cross
        trajectory boundaries). The GIL is released while the Rust core works."""
        xs, us = trajectories(X, U)
        self._setup(xs[0].shape[1], us[0].shape[1])
        self.X_train_, self.U_train_ = xs, us
        self._features_cache = None
        res = _core.fit(self._features(), xs, us, **self._reg())
        self._set_fit(res)
        return self

    def _setup(self, nx: int, nu: int) -> None:
        if self.alpha is None and not (np.isfinite(self.rcond) and 0 <= self.rcond < 1):
            raise _core.KoopfastError(f"rcond must be in [0, 1), got {self.rcond}")
        if self.alpha is not None and not (np.isfinite(self.alpha) and self.alpha > 0):
            raise _core.KoopfastError(f"alpha must be a positive number, got {self.alpha}")
        d = self.dictionary if self.dictionary is not None else Polynomial(3)
        if not isinstance(d, Dictionary):
            raise TypeError(f"dictionary must be a koopfast Dictionary, got {type(d).__name__}")
        self.nx_, self.nu_ = nx, nu
        self.dictionary_ = d.build(nx + nu)

    def _reg(self) -> dict:
        return (
            {"alpha": float(self.alpha)} if self.alpha is not None else {"rcond": float(self.rcond)}
        )

    @property
    def _custom(self) -> bool:
        return isinstance(self.dictionary_, CustomDictionary)

    def _features(self):
        """What the core reads features from for the training data."""
        if not self._custom:
            return self.dictionary_
        if getattr(self, "_features_cache", None) is None:
            self._features_cache = self.dictionary_.features(self.X_train_, self.U_train_)
        return self._features_cache

    def _set_fit(self, res: dict) -> None:
        self.koopman_operator_ = res["koopman_operator"]
        self.gram_ = res["gram"]
        self.cross_ = res["cross"]
        self.rank_ = int(res["rank"])
        self.singular_values_ = res["singular_values"]
        self.n_pairs_ = int(res["n_pairs"])
        self.n_features_ = self.koopman_operator_.shape[0]
        nz = self.nx_ + self.nu_
        self.selection_ = (
            np.array(self.dictionary_.selection, dtype=np.intp)
            if self.dictionary_.selection is not None
            else np.arange(1, nz + 1)
        )
        self._spectrum = None
        if self.rank_ < self.n_features_:
            warnings.warn(
                f"G is rank-deficient: rank {self.rank_} of {self.n_features_} "
                f"at rcond={self.rcond}; "
                "K is the minimum-norm solution",
                RankWarning,
                stacklevel=3,
            )

    def _check_fitted(self) -> None:
        if not hasattr(self, "koopman_operator_"):
            raise _core.KoopfastError(
                f"this {type(self).__name__} is not fitted yet: call fit(X, U) first"
            )

    # -- spectrum ------------------------------------------------------------------------------
    def _spec(self) -> dict:
        self._check_fitted()
        if getattr(self, "_spectrum", None) is None:
            self._spectrum = _core.spectrum(self.koopman_operator_)
        return self._spectrum

    @property
    def eigenvalues_(self) -> np.ndarray:
        """(Q,) complex, by nonincreasing modulus (conjugate pairs: positive imaginary first)."""
        return self._spec()["eigenvalues"]

    @property
    def eigenvectors_(self) -> np.ndarray:
        """``Xi`` (Q, Q) complex: ``K Xi = Xi diag(lambda)``, unit columns."""
        return self._spec()["eigenvectors"]

    @property
    def left_eigenvectors_(self) -> np.ndarray:
        """``W* = inv(Xi)`` (Q, Q) complex; row q is ``w_q*``."""
        return self._spec()["left_eigenvectors"]

    @property
    def modes_(self) -> np.ndarray:
        """Koopman modes ``v_q^T = w_q* B`` as rows (Q, nz) complex."""
        return self.left_eigenvectors_[:, self.selection_]

    @property
    def B_(self) -> np.ndarray:
        """The selection matrix ``B`` (Q, nz) with ``z = Psi(z) B``."""
        self._check_fitted()
        b = np.zeros((self.n_features_, len(self.selection_)))
        b[self.selection_, np.arange(len(self.selection_))] = 1.0
        return b

    # -- evaluation ----------------------------------------------------------------------------
    def transform(self, x, u=None) -> np.ndarray:
        """Dictionary values ``Psi(z)``: (Q,) for one point, (n, Q) for a batch."""
        self._check_fitted()
        z, single = points(x, u, self.nx_, self.nu_)
        psi = self.dictionary_.evaluate(z)["values"]
        return psi[0] if single else psi

    def eigenfunctions(self, x, u=None) -> np.ndarray:
        """``phi(z) = Psi(z) Xi``: (Q,) or (n, Q) complex."""
        return self.transform(x, u) @ self.eigenvectors_

    def predict_lifted(self, x, u=None, koopman_operator=None) -> np.ndarray:
        """The whole one-step prediction ``Psi(z) K B``: (nz,) or (n, nz)."""
        psi = self.transform(x, u)
        k = self.koopman_operator_ if koopman_operator is None else koopman_operator
        return psi @ k[:, self.selection_]

    def predict(self, x, u=None) -> np.ndarray:
        """Next state: (nx,) for one state ``x`` (nx,) and ``u`` (nu,), (n, nx) for a batch."""
        return self.predict_lifted(x, u)[..., : self.nx_]

    def predict_input(self, x, u=None) -> np.ndarray:
        """The input part of the one-step prediction: (nu,) or (n, nu)."""
        return self.predict_lifted(x, u)[..., self.nx_ :]

    def simulate(self, x0, U) -> np.ndarray:
        """Rollout ``x_t+1 = predict(x_t, u_t)`` from ``x0`` (nx,) under ``U`` (T, nu).

        Returns (T+1, nx).
        """
        self._check_fitted()
        x = np.asarray(x0, dtype=np.float64)
        if x.shape != (self.nx_,):
            raise _core.ShapeError(f"x0 must have shape ({self.nx_},), got {x.shape}")
        U = np.asarray(U, dtype=np.float64)
        if U.ndim == 1 and self.nu_ == 1:
            U = U[:, None]
        if U.ndim != 2 or U.shape[1] != self.nu_:
            raise _core.ShapeError(f"U must have shape (T, {self.nu_}), got {U.shape}")
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(U))):
            raise _core.NonFiniteError("x0 or U has NaN or infinite values")
        out = np.empty((U.shape[0] + 1, self.nx_))
        out[0] = x
        f = self.koopman_operator_[:, self.selection_[: self.nx_]]
        for t, u in enumerate(U):
            out[t + 1] = self.transform(out[t], u) @ f
        return out

    def with_koopman_operator(self, koopman_operator: np.ndarray) -> EDMDc:
        """A copy of this model with another ``K`` (same dictionary and training data)."""
        self._check_fitted()
        k = np.asarray(koopman_operator, dtype=np.float64)
        if k.shape != self.koopman_operator_.shape:
            raise _core.ShapeError(f"K must be {self.koopman_operator_.shape}, got {k.shape}")
        m = object.__new__(type(self))
        m.__setstate__(self.__getstate__())
        m.koopman_operator_ = np.array(k)
        m._spectrum = None
        return m

    # -- pickling: the Rust feature map is rebuilt from the hyperparameters --------------------
    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        for k in ("dictionary_", "_features_cache", "_spectrum"):
            state.pop(k, None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._features_cache = None
        self._spectrum = None
        if "nx_" in state:
            d = self.dictionary if self.dictionary is not None else Polynomial(3)
            self.dictionary_ = d.build(self.nx_ + self.nu_)

    def __repr__(self) -> str:
        return f"EDMDc(dictionary={self.dictionary!r}, rcond={self.rcond!r}, alpha={self.alpha!r})"


class GramAccumulator:
    """Chunk-and-merge fitting: accumulate ``G``, ``A`` sums over chunks (or machines), merge, fit.

    ``acc = GramAccumulator(model_template, nx, nu)``; ``acc.add(X, U)``; ``acc.merge(other)``;
    ``model = acc.to_model()``. Accumulators pickle (their sums), so they travel between processes.
    The resulting model keeps no training trajectories (sensitivities then need ``fit``).
    """

    def __init__(self, template: EDMDc, nx: int, nu: int):
        self.template = template
        self.nx, self.nu = nx, nu
        m = EDMDc(template.dictionary, template.rcond, template.alpha)
        m._setup(nx, nu)
        self._dict = m.dictionary_
        if isinstance(self._dict, CustomDictionary):
            raise _core.KoopfastError("chunked fitting needs a built-in dictionary")
        self._acc = _core.GramAccumulator(self._dict.n_features)

    def add(self, X, U=None) -> GramAccumulator:
        xs, us = trajectories(X, U)
        if xs[0].shape[1] != self.nx or us[0].shape[1] != self.nu:
            raise _core.ShapeError(f"chunks must have nx = {self.nx} and nu = {self.nu}")
        self._acc.accumulate(self._dict, xs, us)
        return self

    def merge(self, other: GramAccumulator) -> GramAccumulator:
        self._acc.merge(other._acc)
        return self

    @property
    def n_pairs(self) -> int:
        return self._acc.n_pairs

    def to_model(self, X=None, U=None) -> EDMDc:
        """The fitted model. Give the whole training data ``X``, ``U`` (the chunks' union) to keep
        them on the model, as the sensitivities need; they are not refitted."""
        m = EDMDc(self.template.dictionary, self.template.rcond, self.template.alpha)
        m._setup(self.nx, self.nu)
        m.X_train_, m.U_train_ = [], []
        if X is not None:
            xs, us = trajectories(X, U)
            pairs = sum(len(x) - 1 for x in xs)
            if pairs != self.n_pairs:
                raise _core.ShapeError(
                    f"X, U hold {pairs} snapshot pairs but the accumulator has {self.n_pairs}"
                )
            m.X_train_, m.U_train_ = xs, us
        m._set_fit(self._acc.fit(**m._reg()))
        return m

    def __getstate__(self) -> dict:
        return {"template": self.template, "nx": self.nx, "nu": self.nu, "sums": self._acc.state()}

    def __setstate__(self, state: dict) -> None:
        self.__init__(state["template"], state["nx"], state["nu"])
        self._acc = _core.GramAccumulator.from_state(*state["sums"])
