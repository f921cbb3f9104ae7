"""Bad inputs give a clear koopfast error (a ValueError subclass) that names the problem; nothing
crashes."""

from __future__ import annotations

import warnings

import koopfast as kf
import numpy as np
import pytest


@pytest.fixture(scope="module")
def data(vdp_one):
    X, U = vdp_one
    return X[:120], U[:120]


@pytest.fixture(scope="module")
def model(data):
    return kf.EDMDc(kf.Polynomial(2)).fit(*data)


@pytest.fixture(scope="module")
def sens(model):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kf.RankChangeWarning)
        return kf.NoiseSensitivity(model, kf.UniformNoise(0.0, 0.01), n_samples=4, random_state=0)


def _raises(exc, match):
    """``pytest.raises`` that also requires a KoopfastError (hence a ValueError)."""
    assert issubclass(exc, kf.KoopfastError) and issubclass(exc, ValueError)
    return pytest.raises(exc, match=match)


def test_exception_hierarchy():
    for e in (
        kf.ShapeError,
        kf.NonFiniteError,
        kf.NotEnoughDataError,
        kf.NearRepeatedEigenvaluesError,
        kf.NumericalError,
    ):
        assert issubclass(e, kf.KoopfastError)
    assert issubclass(kf.KoopfastError, ValueError)


# -- shapes and lengths --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "make,match",
    [
        (lambda X, U: (X[:, 0], U), r"X must be a 2-D array"),
        (lambda X, U: (X[None], U), r"X must be a 2-D array"),
        (lambda X, U: (X, U[:-1]), r"120 snapshots but U has 119"),
        (lambda X, U: ([X, X], [U]), r"2 state trajectories but 1 input"),
        (lambda X, U: ([X, X[:, :1]], [U, U]), r"X\[1\] has 1 states"),
        (lambda X, U: ([X, X], [U, np.hstack([U, U])]), r"U\[1\] has 2 inputs"),
        (lambda X, U: ([], []), r"no trajectory"),
    ],
)
def test_fit_shapes(make, match, data):
    with _raises(kf.ShapeError, match):
        kf.EDMDc(kf.Polynomial(2)).fit(*make(*data))


@pytest.mark.parametrize("where", ["X", "U", "list"])
@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_fit_non_finite(where, bad, data):
    X, U = (a.copy() for a in data)
    if where == "U":
        U[7, 0] = bad
        args, match = (X, U), r"U has NaN or infinite"
    elif where == "X":
        X[7, 1] = bad
        args, match = (X, U), r"X has NaN or infinite"
    else:
        X2 = X.copy()
        X2[3, 0] = bad
        args, match = ([X, X2], [U, U]), r"X\[1\] has NaN or infinite"
    with _raises(kf.NonFiniteError, match):
        kf.EDMDc(kf.Polynomial(2)).fit(*args)


@pytest.mark.parametrize("lengths", [[1], [0], [1, 1, 1]])
def test_fewer_than_two_snapshots_everywhere(lengths, data):
    X, U = data
    xs = [X[:n] for n in lengths]
    us = [U[:n] for n in lengths]
    with _raises(kf.NotEnoughDataError, r"fewer than two snapshots"):
        kf.EDMDc(kf.Polynomial(2)).fit(xs, us)


def test_a_single_short_trajectory_among_others_is_fine(data):
    X, U = data
    m = kf.EDMDc(kf.Polynomial(2)).fit([X[:1], X[1:]], [U[:1], U[1:]])
    assert m.n_pairs_ == len(X) - 2


# -- dictionary options --------------------------------------------------------------------------
@pytest.mark.parametrize(
    "d,exc,match",
    [
        (
            kf.RadialBasis(np.zeros((2, 3)), kind="multiquadric"),
            kf.KoopfastError,
            r"unknown RBF kind",
        ),
        (kf.RadialBasis(np.zeros((2, 2))), kf.ShapeError, r"centers must be \(n_centers, 3\)"),
        (
            kf.RadialBasis(np.zeros((2, 3)), kind="gaussian", epsilon=-1.0),
            kf.KoopfastError,
            r"epsilon",
        ),
        (
            kf.RadialBasis(np.zeros((2, 3)), kind="gaussian", epsilon=np.nan),
            kf.KoopfastError,
            r"epsilon",
        ),
        (kf.RadialBasis(np.full((2, 3), np.nan)), kf.KoopfastError, r"centers has a NaN"),
        (kf.Polynomial(0), kf.KoopfastError, r"degree must be (an integer )?>= 1"),
        (kf.Trigonometric(angles=[3]), kf.KoopfastError, r"angles\[0\] = 3 is out of range"),
        (kf.Trigonometric(angles=[0], multipliers=[5]), kf.KoopfastError, r"multipliers\[0\] = 5"),
        (kf.Trigonometric(angles=[]), kf.KoopfastError, r"angles"),
    ],
)
def test_bad_dictionary_options(d, exc, match, data):
    with _raises(exc, match):
        kf.EDMDc(d).fit(*data)


@pytest.mark.parametrize(
    "d", [kf.Polynomial(-1), kf.Trigonometric(angles=[-1])], ids=["degree", "angle"]
)
def test_negative_dictionary_options(d, data):
    with pytest.raises(kf.KoopfastError):
        kf.EDMDc(d).fit(*data)


def test_non_integer_degree(data):
    with pytest.raises(TypeError, match="degree must be an integer"):
        kf.EDMDc(kf.Polynomial(1.5)).fit(*data)


def test_empty_concat(data):
    with pytest.raises(ValueError, match="at least one dictionary"):
        kf.EDMDc(kf.Concat()).fit(*data)


def test_not_a_dictionary(data):
    with pytest.raises(TypeError, match="koopfast Dictionary"):
        kf.EDMDc(dictionary="poly").fit(*data)


def test_custom_dictionary_bad_output(data):
    with _raises(kf.ShapeError, r"must return J of shape"):
        kf.EDMDc(kf.CustomDictionary(lambda Z: (Z, Z))).fit(*data)
    with _raises(kf.NonFiniteError, r"user dictionary returned NaN"):
        kf.EDMDc(kf.CustomDictionary(lambda Z: (Z * np.nan, np.zeros(Z.shape + (3,))))).fit(*data)


def test_custom_dictionary_without_hessian_at_order_2(data):
    eye = np.vstack([np.zeros((1, 3)), np.eye(3)])
    d = kf.CustomDictionary(
        lambda Z: (np.hstack([np.ones((len(Z), 1)), Z]), np.broadcast_to(eye, (len(Z), 4, 3)))
    )
    m = kf.EDMDc(d).fit(*data)
    with _raises(kf.KoopfastError, r"second derivatives"):
        kf.NoiseSensitivity(m, kf.UniformNoise(0, 0.1), estimator="second_order")


# -- regularization ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kw,match",
    [
        ({"rcond": -1.0}, r"rcond must be in \[0, 1\)"),
        ({"rcond": None}, r"rcond must be in \[0, 1\)"),
        ({"rcond": 1.0}, r"rcond must be in \[0, 1\)"),
        ({"rcond": np.nan}, r"rcond must be in \[0, 1\)"),
        ({"alpha": 0.0}, r"alpha must be a positive number"),
        ({"alpha": -1e-3}, r"alpha must be a positive number"),
        ({"alpha": np.inf}, r"alpha must be a positive number"),
    ],
)
def test_bad_regularization(kw, match, data):
    with _raises(kf.KoopfastError, match):
        kf.EDMDc(kf.Polynomial(2), **kw).fit(*data)


# -- prediction inputs ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "x,u,exc,match",
    [
        ([np.nan, 0.0], [0.0], kf.NonFiniteError, r"NaN or infinite"),
        ([0.0, 0.0], [np.inf], kf.NonFiniteError, r"NaN or infinite"),
        ([0.0, 0.0, 0.0], [0.0], kf.ShapeError, r"x must be \(2,\) or \(n, 2\)"),
        ([0.0, 0.0], [0.0, 0.0], kf.ShapeError, r"u must be \(1,\) or \(n, 1\)"),
        ([0.0, 0.0], None, kf.ShapeError, r"u must be"),
        (np.zeros((3, 2)), np.zeros((2, 1)), kf.ShapeError, r"u must be .* matching x"),
    ],
)
def test_predict_inputs(x, u, exc, match, model, sens):
    for f in (
        model.predict,
        model.predict_input,
        model.transform,
        sens.prediction_error,
        sens.prediction_std,
    ):
        with _raises(exc, match):
            f(x, u)


def test_simulate_non_finite(model):
    with _raises(kf.NonFiniteError, r"NaN or infinite"):
        model.simulate([np.nan, 0.0], np.zeros((5, 1)))
    with _raises(kf.NonFiniteError, r"NaN or infinite"):
        model.simulate([0.0, 0.0], np.full((5, 1), np.nan))


def test_simulate_bad_x0(model):
    with pytest.raises(kf.ShapeError):
        model.simulate([0.0, 0.0, 0.0], np.zeros((5, 1)))


def test_simulate_bad_U(model):
    with pytest.raises(kf.ShapeError):
        model.simulate([0.0, 0.0], np.zeros((5, 2)))


def test_with_koopman_operator_errors(model):
    with _raises(kf.ShapeError, r"K must be \(10, 10\)"):
        model.with_koopman_operator(np.eye(3))
    with _raises(kf.NonFiniteError, r"K has NaN or infinite"):
        _ = model.with_koopman_operator(np.full((10, 10), np.nan)).eigenvalues_


# -- unfitted models -----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "use",
    [
        lambda m, X, U: m.eigenvalues_,
        lambda m, X, U: m.modes_,
        lambda m, X, U: m.transform(X[0], U[0]),
        lambda m, X, U: m.eigenfunctions(X[0], U[0]),
        lambda m, X, U: m.simulate(X[0], U[:3]),
        lambda m, X, U: m.with_koopman_operator(np.eye(10)),
        lambda m, X, U: kf.delta_koopman(m, X),
        lambda m, X, U: kf.NoiseSensitivity(m, kf.UniformNoise(0, 0.1)),
    ],
    ids=[
        "eigenvalues",
        "modes",
        "transform",
        "eigenfunctions",
        "simulate",
        "with_K",
        "delta_koopman",
        "sensitivity",
    ],
)
def test_unfitted(use, data):
    with _raises(kf.KoopfastError, r"not fitted yet: call fit"):
        use(kf.EDMDc(), *data)


@pytest.mark.parametrize(
    "use",
    [
        lambda m, X, U: m.predict(X[0], U[0]),
        lambda m, X, U: m.predict_input(X[0], U[0]),
        lambda m, X, U: m.predict_lifted(X[0], U[0]),
        lambda m, X, U: m.B_,
    ],
    ids=["predict", "predict_input", "predict_lifted", "B_"],
)
def test_unfitted_predict(use, data):
    with pytest.raises(kf.KoopfastError, match="not fitted"):
        use(kf.EDMDc(), *data)


def test_chunked_model_has_no_trajectories(data):
    acc = kf.GramAccumulator(kf.EDMDc(kf.Polynomial(2)), 2, 1).add(*data)
    m = acc.to_model()
    with _raises(kf.KoopfastError, r"keeps no training trajectories"):
        kf.delta_koopman(m, data[0])
    with _raises(kf.KoopfastError, r"keeps no training trajectories"):
        kf.NoiseSensitivity(m, kf.UniformNoise(0, 0.1))


def test_gram_accumulator_errors(data):
    X, U = data
    acc = kf.GramAccumulator(kf.EDMDc(kf.Polynomial(2)), 2, 1)
    with _raises(kf.ShapeError, r"nx = 2 and nu = 1"):
        acc.add(X, np.hstack([U, U]))
    with _raises(kf.NotEnoughDataError, r"no snapshot pair"):
        acc.to_model()
    with _raises(kf.ShapeError, r"Q = 10 and Q = 20"):
        acc.merge(kf.GramAccumulator(kf.EDMDc(kf.Polynomial(3)), 2, 1))
    with _raises(kf.KoopfastError, r"built-in dictionary"):
        kf.GramAccumulator(kf.EDMDc(kf.CustomDictionary(lambda Z: (Z, Z))), 2, 1)


# -- sensitivity arguments -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "make,match",
    [
        (lambda X: X[:-1], r"dX\[0\] must have the shape.*\(120, 2\).*\(119, 2\)"),
        (lambda X: X[:, :1], r"dX\[0\] must have 2 columns"),
        (lambda X: np.hstack([X, X[:, :1]]), r"dX\[0\] must have 2 columns"),
        (lambda X: [X, X], r"one array per training trajectory: got 2"),
    ],
)
def test_bad_dX(make, match, model, data):
    with _raises(kf.ShapeError, match):
        kf.delta_koopman(model, make(data[0]))


def test_non_finite_dX(model, data):
    with _raises(kf.NonFiniteError, r"dX\[0\] has NaN"):
        kf.delta_koopman(model, data[0] * np.nan)


@pytest.mark.parametrize(
    "noise",
    [
        kf.UniformNoise([0, 0, 0], [1, 1, 1]),
        kf.GaussianNoise([0, 0, 0], [1, 1, 1]),
        kf.SampledNoise(np.zeros((4, 3))),
    ],
    ids=["uniform", "gaussian", "sampled"],
)
def test_noise_with_wrong_nx_is_a_value_error(noise, model):
    with pytest.raises(ValueError, match=r"3 states"):
        kf.NoiseSensitivity(model, noise)


def test_noise_with_wrong_nx_is_a_koopfast_error(model):
    with pytest.raises(kf.KoopfastError):
        kf.NoiseSensitivity(model, kf.UniformNoise([0, 0, 0], [1, 1, 1]))


def test_bad_sensitivity_options(model, sens):
    with pytest.raises(TypeError, match="noise must be a koopfast.noise model"):
        kf.NoiseSensitivity(model, 0.1)
    with _raises(kf.KoopfastError, r"estimator must be one of"):
        kf.NoiseSensitivity(model, kf.UniformNoise(0, 0.1), estimator="third_order")
    with _raises(kf.KoopfastError, r"n_samples must be a nonnegative integer"):
        kf.NoiseSensitivity(model, kf.UniformNoise(0, 0.1), n_samples=-1)
    with _raises(kf.KoopfastError, r"method must be 'direct' or 'modal'"):
        sens.error_matrix(method="spectral")
    with _raises(kf.KoopfastError, r"horizon must be a positive integer"):
        sens.error_matrix(horizon=0)
    with _raises(kf.KoopfastError, r"n_modes must be in 1..10"):
        sens.error_matrix(method="modal", n_modes=0)
    with _raises(kf.KoopfastError, r"n_modes must be in 1..10"):
        sens.error_matrix(method="modal", n_modes=11)
    with _raises(kf.KoopfastError, r"n_modes with horizon > 1"):
        sens.error_matrix(method="modal", n_modes=3, horizon=2)
    with _raises(kf.KoopfastError, r"outputs must be 'state' or 'all'"):
        sens.online(outputs="everything")


def test_online_bad_inputs(sens):
    est = sens.online()
    with _raises(kf.NonFiniteError, r"NaN or infinite"):
        est.step([np.nan, 0.0], [0.0])
    with _raises(kf.NonFiniteError, r"NaN or infinite"):
        est.corrected([0.0, 0.0], [np.inf])
    with _raises(kf.ShapeError, r"x must be \(2,\)"):
        est.step([0.0, 0.0, 0.0], [0.0])
    with _raises(kf.ShapeError, r"u must be \(1,\)"):
        est.step([0.0, 0.0], [0.0, 1.0])
    with _raises(kf.ShapeError, r"step takes one state"):
        est.step(np.zeros((3, 2)), np.zeros((3, 1)))
    with _raises(kf.ShapeError, r"u must be .* matching x"):
        est.step_batch(np.zeros((3, 2)), np.zeros((2, 1)))
    with _raises(kf.NonFiniteError, r"x or u has NaN"):
        est.step_batch(np.full((3, 2), np.nan), np.zeros((3, 1)))


# -- near-repeated eigenvalues -------------------------------------------------------------------
@pytest.fixture(scope="module")
def repeated(model):
    """A model whose K = P diag(d) P^-1 has the double eigenvalue 0.5 (modes 2 and 3)."""
    rng = np.random.default_rng(0)
    P = np.eye(10) + 0.1 * rng.standard_normal((10, 10))
    d = np.array([1.0, 0.9, 0.5, 0.5, 0.3, 0.2, 0.1, -0.1, -0.2, -0.3])
    m2 = model.with_koopman_operator(P @ np.diag(d) @ np.linalg.inv(P))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kf.RankChangeWarning)
        s = kf.NoiseSensitivity(m2, kf.UniformNoise(0.0, 0.01), n_samples=4, random_state=0)
    return m2, s


def test_repeated_eigenvalues_all_modes_fall_back(repeated):
    m2, s = repeated
    np.testing.assert_allclose(m2.eigenvalues_[2:4], 0.5, atol=1e-10)
    with pytest.warns(kf.ModalFallbackWarning, match=r"eigenvalues 2 .* and 3"):
        D = s.error_matrix(method="modal")
    np.testing.assert_array_equal(D, s.error_matrix(method="direct"))
    with pytest.warns(kf.ModalFallbackWarning):
        D3 = s.error_matrix(method="modal", horizon=3)
    np.testing.assert_array_equal(D3, s.error_matrix(method="direct", horizon=3))
    with pytest.warns(kf.ModalFallbackWarning):
        assert s.delta_eigenvalues_ is None
    with _raises(kf.NearRepeatedEigenvaluesError, r"undefined"):
        s.spectral_margin()


@pytest.mark.parametrize("n_modes", [3, 5])
def test_repeated_eigenvalues_truncated_modal_refuses(n_modes, repeated):
    _, s = repeated
    with _raises(kf.NearRepeatedEigenvaluesError, r"eigenvalues 2 .* and 3 .* differ by"):
        s.error_matrix(method="modal", n_modes=n_modes)
    with _raises(kf.NearRepeatedEigenvaluesError, r"differ by"):
        s.online(method="modal", n_modes=n_modes)
