"""EDMD with control (EDMDc), a scikit-learn-style estimator over the Rust core's fitted model."""

from __future__ import annotations

import copy
import warnings

import numpy as np

from . import _core
from ._params import Params
from ._validation import as_real_array, check_count, real_number, trajectories
from .dictionary import CustomDictionary, Dictionary, Polynomial, coordinate_names


class RankWarning(UserWarning):
    """``G`` is rank-deficient: the pseudo-inverse dropped some directions."""


class NotFittedError(_core.KoopfastError, AttributeError):
    """The estimator is used before ``fit``: both a ``KoopfastError`` and an ``AttributeError``
    (so ``hasattr(unfitted, "eigenvalues_")`` is False, as scikit-learn expects)."""


def _regularization(rcond, alpha) -> dict:
    """The core's keyword arguments of the inverse of ``G``: coerced to floats here, checked by
    the core (``model::regularization``, the one rule)."""
    rcond, alpha = (
        None if v is None else real_number(v, n) for n, v in (("rcond", rcond), ("alpha", alpha))
    )
    rcond, alpha = _core.regularization_of(rcond, alpha)
    return {"rcond": rcond} if alpha is None else {"alpha": alpha}


#: The default dictionary of the estimators' signatures (``set_params`` never mutates it: a nested
#: ``dictionary__degree`` first replaces it by a copy).
DEFAULT_DICTIONARY = Polynomial(3)


def _dictionary(d) -> Dictionary:
    d = DEFAULT_DICTIONARY if d is None else d
    if not isinstance(d, Dictionary):
        raise TypeError(f"dictionary must be a koopfast Dictionary, got {type(d).__name__}")
    return d


class _Fitted:
    """Fitted attributes read from the core model ``model_`` (read-only arrays)."""

    def _m(self) -> _core.FittedModel:
        try:
            return self.__dict__["model_"]
        except KeyError:
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted yet: call fit(X, U) first"
            ) from None

    def _check_fitted(self) -> None:
        self._m()

    @property
    def koopman_operator_(self) -> np.ndarray:
        """``K`` (Q, Q): ``Psi(z_t) K B`` predicts ``z_t+1``."""
        return self._m().koopman_operator

    @property
    def gram_(self) -> np.ndarray:
        """``G = PsiX^T PsiX / M`` (Q, Q)."""
        return self._m().gram

    @property
    def cross_(self) -> np.ndarray:
        """``A = PsiX^T PsiY / M`` (Q, Q)."""
        return self._m().cross

    @property
    def rank_(self) -> int:
        """Numerical rank of ``G`` under ``rcond``."""
        return self._m().rank

    @property
    def singular_values_(self) -> np.ndarray:
        """Eigenvalues of ``G`` (its singular values), nonincreasing (Q,)."""
        return self._m().singular_values

    @property
    def n_pairs_(self) -> int:
        """``M``, the number of snapshot pairs (never across trajectories)."""
        return self._m().n_pairs

    @property
    def n_features_(self) -> int:
        """``Q``."""
        return self._m().n_features

    @property
    def selection_(self) -> np.ndarray:
        """The features equal to the coordinates of ``z`` (nz,): the columns of ``B``."""
        return np.array(self._m().selection, dtype=np.intp)

    @property
    def B_(self) -> np.ndarray:
        """The selection matrix ``B`` (Q, nz) with ``z = Psi(z) B``."""
        sel = self.selection_
        b = np.zeros((self.n_features_, sel.size))
        b[sel, np.arange(sel.size)] = 1.0
        return b

    @property
    def eigenvalues_(self) -> np.ndarray:
        """(Q,) complex, by nonincreasing modulus (conjugate pairs: positive imaginary first)."""
        return self._m().eigenvalues

    @property
    def eigenvectors_(self) -> np.ndarray:
        """``Xi`` (Q, Q) complex: ``K Xi = Xi diag(lambda)``, unit columns."""
        return self._m().eigenvectors

    @property
    def left_eigenvectors_(self) -> np.ndarray:
        """``W* = inv(Xi)`` (Q, Q) complex; row q is ``w_q*``."""
        return self._m().left_eigenvectors

    @property
    def modes_(self) -> np.ndarray:
        """Koopman modes ``v_q^T = w_q* B`` as rows (Q, nz) complex."""
        return self.left_eigenvectors_[:, self.selection_]

    @property
    def X_train_(self) -> list[np.ndarray]:
        """Copies of the training states, one (T_k, nx) array per trajectory."""
        return self._m().training_data()[0]

    @property
    def U_train_(self) -> list[np.ndarray]:
        """Copies of the training inputs, one (T_k, nu) array per trajectory."""
        return self._m().training_data()[1]


class EDMDc(Params, _Fitted):
    """Koopman operator with control from snapshot data: ``K = pinv(G) A``.

    Parameters
    ----------
    dictionary : Dictionary, default Polynomial(degree=3)
        Observables ``Psi(z)`` of ``z = [x, u]``.
    rcond : float, default 1e-12
        Relative cutoff of the truncated pseudo-inverse of ``G``.
    alpha : float or None
        If given, Tikhonov regularization ``(G + alpha I)^-1 A`` instead of the pseudo-inverse.

    Attributes
    ----------
    model_ : koopfast._core.FittedModel
        The core model, which owns the fitted state; the read-only properties below
        (``koopman_operator_``, ``gram_``, ``cross_``, ``rank_``, ``singular_values_``,
        ``n_pairs_``, ``n_features_``, ``selection_``, ``B_``, ``eigenvalues_``,
        ``eigenvectors_``, ``left_eigenvectors_``, ``modes_``, ``X_train_``, ``U_train_``) read
        it. Use ``with_koopman_operator`` for a model with another ``K``.
    nx_, nu_ : int
        State and input dimensions; ``n_features_in_`` equals ``nx_``.
    dictionary_ : Dictionary
        The dictionary built for ``nz = nx + nu``.

    Notes
    -----
    Cross-validation: pass lists of trajectories (``X`` a list of (T_k, nx) arrays, ``U`` the
    matching list); scikit-learn's splitters then split by trajectory, so no snapshot pair ever
    crosses a boundary. Splitting one long array by rows would join the rows around each held-out
    fold into false pairs.
    """

    def __init__(
        self, dictionary: Dictionary | None = DEFAULT_DICTIONARY, rcond: float = 1e-12, alpha=None
    ):
        self.dictionary = dictionary
        self.rcond = rcond
        self.alpha = alpha

    # -- fitting -------------------------------------------------------------------------------
    def fit(self, X, U=None) -> EDMDc:
        """Fits on ``X`` (T, nx) and ``U`` (T, nu), or lists of trajectories (pairs never cross
        trajectory boundaries). The data are copied; the GIL is released while the core works."""
        reg = _regularization(self.rcond, self.alpha)
        d = _dictionary(self.dictionary)
        xs, us = trajectories(X, U)
        nx, nu = xs[0].shape[1], us[0].shape[1]
        built = d.build(nx + nu)
        features = built.features(xs, us) if isinstance(built, CustomDictionary) else built
        model = _core.FittedModel.fit(features, xs, us, **reg)
        self._set_model(model, built)
        return self

    def _set_model(self, model: _core.FittedModel, built) -> None:
        for k in [k for k in vars(self) if k.endswith("_")]:
            del self.__dict__[k]
        self.model_ = model
        self.dictionary_ = built
        self.nx_, self.nu_ = model.nx, model.nu
        self.n_features_in_ = model.nx
        if model.rank < model.n_features:
            warnings.warn(
                f"G is rank-deficient: rank {model.rank} of {model.n_features} "
                f"at rcond={self.rcond}; K is the minimum-norm solution",
                RankWarning,
                stacklevel=3,
            )

    @property
    def _custom(self) -> bool:
        return isinstance(self.__dict__.get("dictionary_"), CustomDictionary)

    # -- evaluation ----------------------------------------------------------------------------
    def _user_features(self, x, u) -> tuple[np.ndarray, bool]:
        z, single = _core.stack_points(x, u, self.nx_, self.nu_)
        return self.dictionary_.evaluate(z, jacobian=False).values, single

    def _apply(self, x, u, outputs: int, delta_koopman=None) -> np.ndarray:
        """A user dictionary: features in Python, the product ``Psi C`` in the core."""
        psi, single = self._user_features(x, u)
        out = self.model_.apply_features(psi, outputs, delta_koopman)
        return out[0] if single else out

    def predict(self, x, u=None) -> np.ndarray:
        """Next state: (nx,) for one state ``x`` (nx,) and ``u`` (nu,), (n, nx) for a batch.
        Without ``u``, ``x`` may hold whole ``z = [x, u]`` rows (as a ``Pipeline`` passes them)."""
        m = self._m()
        if self._custom:
            return self._apply(x, u, self.nx_)
        return m.predict(x, u)

    def predict_lifted(self, x, u=None) -> np.ndarray:
        """The whole one-step prediction ``Psi(z) K B``: (nz,) or (n, nz)."""
        m = self._m()
        if self._custom:
            return self._apply(x, u, self.nx_ + self.nu_)
        return m.predict_lifted(x, u)

    def predict_input(self, x, u=None) -> np.ndarray:
        """The input part of the one-step prediction: (nu,) or (n, nu)."""
        return self.predict_lifted(x, u)[..., self.nx_ :]

    def prediction_error(self, x, u, delta_koopman) -> np.ndarray:
        """The change of the one-step state prediction when ``K`` changes by ``delta_koopman``
        (Q, Q): ``Psi(z) dK B[:, :nx]``, (nx,) or (n, nx)."""
        m = self._m()
        dk = as_real_array(delta_koopman, "delta_koopman")
        if self._custom:
            return self._apply(x, u, self.nx_, dk)
        return m.prediction_error(x, u, dk)

    def transform(self, x, u=None) -> np.ndarray:
        """Dictionary values ``Psi(z)``: (Q,) for one point, (n, Q) for a batch."""
        m = self._m()
        if self._custom:
            psi, single = self._user_features(x, u)
            return psi[0] if single else psi
        return m.transform(x, u)

    def eigenfunctions(self, x, u=None) -> np.ndarray:
        """``phi(z) = Psi(z) Xi``: (Q,) or (n, Q) complex."""
        return self.transform(x, u) @ self.eigenvectors_

    def simulate(self, x0, U) -> np.ndarray:
        """Rollout ``x_t+1 = predict(x_t, u_t)`` from ``x0`` (nx,) under ``U`` (T, nu).

        Returns (T+1, nx)."""
        m = self._m()
        if self._custom:
            raise _core.KoopfastError("simulate needs a built-in dictionary")
        return m.simulate(x0, U)

    def score(self, X, U=None) -> float:
        """One-step R^2 of the state prediction over the snapshot pairs of ``X``, ``U`` (arrays
        or lists of trajectories), averaged uniformly over the states."""
        self._m()
        xs, us = trajectories(X, U)
        if xs[0].shape[1] != self.nx_ or us[0].shape[1] != self.nu_:
            raise _core.ShapeError(
                f"score needs trajectories of {self.nx_} states and {self.nu_} inputs"
            )
        true = np.vstack([x[1:] for x in xs])
        if true.shape[0] == 0:
            raise _core.NotEnoughDataError("score needs at least one snapshot pair")
        pred = np.vstack(
            [self.predict(x[:-1], u[:-1]) for x, u in zip(xs, us, strict=True) if len(x) > 1]
        )
        ss_res = np.sum((true - pred) ** 2, axis=0)
        ss_tot = np.sum((true - true.mean(axis=0)) ** 2, axis=0)
        r2 = np.where(ss_tot > 0, 1.0 - ss_res / np.where(ss_tot > 0, ss_tot, 1.0), 0.0)
        return float(np.mean(r2))

    def get_feature_names_out(self, input_features=None) -> np.ndarray:
        """Names of the dictionary's features (Q,), for coordinates named ``input_features``
        (default ``x0.., u0..``)."""
        m = self._m()
        names = coordinate_names(m.nx, m.nu) if input_features is None else list(input_features)
        if len(names) != m.nx + m.nu:
            raise _core.ShapeError(f"input_features must name the {m.nx + m.nu} coordinates of z")
        return np.asarray(_dictionary(self.dictionary).feature_names(names), dtype=object)

    def with_koopman_operator(self, koopman_operator) -> EDMDc:
        """A copy of this model with another ``K`` (same dictionary, training data, G and A)."""
        m = self._m()
        new = type(self)(**self.get_params(deep=False))
        new.__dict__.update({k: v for k, v in vars(self).items() if k.endswith("_")})
        new.model_ = m.with_koopman_operator(as_real_array(koopman_operator, "koopman_operator"))
        return new

    def __sklearn_tags__(self):
        from sklearn.utils import Tags, TargetTags

        return Tags(estimator_type="regressor", target_tags=TargetTags(required=False))


class GramAccumulator:
    """Chunk-and-merge fitting: accumulate ``G``, ``A`` sums over chunks (or machines), merge, fit.

    ``acc = GramAccumulator(EDMDc(...), nx, nu)``; ``acc.add(X, U)``; ``acc.merge(other)``;
    ``model = acc.to_model()``. Accumulators pickle (their sums), so they travel between
    processes, and ``add`` may be called from several threads at once.
    """

    def __init__(self, template: EDMDc, nx: int, nu: int):
        if not isinstance(template, EDMDc):
            raise TypeError(f"template must be an EDMDc, got {type(template).__name__}")
        # The template's parameters as they are now: a later set_params on it changes nothing.
        self.template = copy.deepcopy(template)
        d = _dictionary(template.dictionary)
        if isinstance(d, CustomDictionary):
            raise _core.KoopfastError("chunked fitting needs a built-in dictionary")
        self._reg = _regularization(template.rcond, template.alpha)
        nx, nu = check_count(nx, "nx", 1, 2**31), check_count(nu, "nu", 0, 2**31)
        self._acc = _core.GramAccumulatorCore(d.build(nx + nu), nx, nu)

    def add(self, X, U=None) -> GramAccumulator:
        xs, us = trajectories(X, U)
        self._acc.accumulate(xs, us)
        return self

    def merge(self, other: GramAccumulator) -> GramAccumulator:
        if not isinstance(other, GramAccumulator):
            raise TypeError(f"can only merge a GramAccumulator, got {type(other).__name__}")
        self._acc.merge(other._acc)
        return self

    @property
    def n_pairs(self) -> int:
        return self._acc.n_pairs

    def to_model(self, X=None, U=None) -> EDMDc:
        """The fitted model. Give the whole training data ``X``, ``U`` (the chunks' union) to keep
        them on the model, as the sensitivities need; they are not refitted."""
        xs, us = trajectories(X, U) if X is not None else (None, None)
        model = self._acc.to_model(**self._reg, xs=xs, us=us)
        m = EDMDc(**self.template.get_params(deep=False))
        m._set_model(model, model.dictionary)
        return m
