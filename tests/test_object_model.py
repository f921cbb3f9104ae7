"""The object model: exceptions that pickle across processes, scikit-learn's estimator protocol,
immutable fitted state, and core objects shared by many threads."""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import pickle
import threading

import koopfast as kf
import numpy as np
import pytest
from koopfast.systems import collect_vanderpol

EXCEPTIONS = [
    kf.KoopfastError,
    kf.ShapeError,
    kf.NonFiniteError,
    kf.NotEnoughDataError,
    kf.NearRepeatedEigenvaluesError,
    kf.NumericalError,
    kf.UnsupportedError,
    kf.ResourceLimitError,
    kf.NotFittedError,
]


@pytest.fixture(scope="module")
def trajs():
    out = [collect_vanderpol(150, rng=s) for s in range(6)]
    return [x for x, _ in out], [u for _, u in out]


@pytest.fixture(scope="module")
def fitted(trajs):
    xs, us = trajs
    return kf.EDMDc(kf.Polynomial(2)).fit(xs, us)


# -- exceptions ------------------------------------------------------------------------------------
@pytest.mark.parametrize("exc", EXCEPTIONS, ids=lambda e: e.__name__)
def test_every_exception_pickles(exc):
    e = pickle.loads(pickle.dumps(exc("the message")))
    assert type(e) is exc and str(e) == "the message"
    assert issubclass(exc, kf.KoopfastError) and issubclass(exc, ValueError)
    assert exc.__module__ in ("koopfast._core", "koopfast.edmd")


def _fit_in_worker(n_rows):
    import koopfast as kf_

    return kf_.EDMDc().fit(np.zeros((n_rows, 2)), np.zeros((n_rows, 1)))


def test_worker_error_arrives_with_its_message():
    with cf.ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        fut = pool.submit(_fit_in_worker, 1)
        with pytest.raises(kf.NotEnoughDataError, match="fewer than two snapshots"):
            fut.result()


# -- scikit-learn ----------------------------------------------------------------------------------
def test_get_set_params_without_sklearn():
    m = kf.EDMDc(kf.Polynomial(2), rcond=1e-10)
    assert m.get_params(deep=False) == {"dictionary": m.dictionary, "rcond": 1e-10, "alpha": None}
    assert m.get_params()["dictionary__degree"] == 2
    assert m.set_params(dictionary__degree=4, alpha=1e-3) is m
    assert m.dictionary.degree == 4 and m.alpha == 1e-3
    with pytest.raises(ValueError, match="invalid parameter 'degree'"):
        m.set_params(degree=3)
    # __init__ stores its arguments unchanged (no copies, no conversion)
    c = [[0.0, 0.0, 0.0]]
    assert kf.RadialBasis(c).centers is c
    parts = (kf.Polynomial(2),)
    assert kf.Concat(parts=parts).parts is parts


def test_sklearn_clone_grid_search_and_pipeline(trajs):
    base = pytest.importorskip("sklearn.base")
    ms = pytest.importorskip("sklearn.model_selection")
    pipeline = pytest.importorskip("sklearn.pipeline")
    validation = pytest.importorskip("sklearn.utils.validation")
    xs, us = trajs
    m = kf.EDMDc(kf.Concat(kf.Polynomial(2), kf.Trigonometric([1], [2])), rcond=1e-11)
    c = base.clone(m)
    assert c is not m and repr(c) == repr(m) and c.dictionary is not m.dictionary
    # lists of trajectories: the folds split by trajectory, never inside one
    g = ms.GridSearchCV(
        kf.EDMDc(kf.Polynomial(1)), {"dictionary__degree": [1, 2, 3]}, cv=ms.KFold(3)
    ).fit(xs, us)
    assert g.best_params_ == {"dictionary__degree": 3}
    scores = g.cv_results_["mean_test_score"]
    assert scores[2] > max(scores[:2]), scores  # the cubic Van der Pol needs degree 3
    p = pipeline.Pipeline([("edmd", kf.EDMDc(kf.Polynomial(3)))]).fit(xs[0], us[0])
    z = np.hstack([xs[1][:5], us[1][:5]])
    np.testing.assert_array_equal(p.predict(z), p[-1].predict(xs[1][:5], us[1][:5]))
    validation.check_is_fitted(p[-1])
    exceptions = pytest.importorskip("sklearn.exceptions")
    with pytest.raises(exceptions.NotFittedError):
        validation.check_is_fitted(kf.EDMDc())


def test_unfitted_attributes_are_missing_not_errors():
    m = kf.EDMDc()
    for name in ("eigenvalues_", "koopman_operator_", "X_train_", "model_", "B_"):
        assert not hasattr(m, name)
    with pytest.raises(kf.NotFittedError, match="not fitted yet"):
        m.predict([0.0, 0.0], [0.0])
    assert isinstance(kf.NotFittedError("x"), AttributeError)


def test_score_is_the_one_step_r2(fitted, trajs):
    xs, us = trajs
    true = np.vstack([x[1:] for x in xs])
    pred = np.vstack([fitted.predict(x[:-1], u[:-1]) for x, u in zip(xs, us, strict=True)])
    r2 = 1 - ((true - pred) ** 2).sum(0) / ((true - true.mean(0)) ** 2).sum(0)
    assert fitted.score(xs, us) == pytest.approx(r2.mean(), rel=1e-12)
    names = fitted.get_feature_names_out()
    assert list(names[:4]) == ["1", "x0", "x1", "u0"] and len(names) == fitted.n_features_
    assert list(fitted.get_feature_names_out(["p", "v", "f"])[4:6]) == ["p p", "p v"]
    assert fitted.n_features_in_ == 2


# -- immutable fitted state ------------------------------------------------------------------------
def test_fitted_data_are_copied_and_arrays_read_only(trajs):
    xs, us = trajs
    X, U = xs[0].copy(), us[0].copy()
    m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    noise = kf.UniformNoise(0.0, 0.01)
    before = kf.NoiseSensitivity(m, noise, estimator="second_order", n_samples=0).delta_koopman_
    k = m.koopman_operator_.copy()
    X[:] = 0.0  # the caller edits its arrays after fit
    np.testing.assert_array_equal(m.X_train_[0], xs[0])
    after = kf.NoiseSensitivity(m, noise, estimator="second_order", n_samples=0).delta_koopman_
    np.testing.assert_array_equal(before, after)
    with pytest.raises(ValueError, match="read-only"):
        m.koopman_operator_[0, 0] = 1.0
    np.testing.assert_array_equal(m.koopman_operator_, k)
    m2 = m.with_koopman_operator(2 * k)
    np.testing.assert_array_equal(m2.koopman_operator_, 2 * k)
    assert not np.allclose(m2.eigenvalues_, m.eigenvalues_)  # no stale spectrum
    np.testing.assert_array_equal(m.koopman_operator_, k)


def test_pickle_round_trips(fitted, trajs):
    xs, us = trajs
    for m in (fitted, fitted.with_koopman_operator(0.5 * fitted.koopman_operator_)):
        m2 = pickle.loads(pickle.dumps(m))
        np.testing.assert_array_equal(m2.koopman_operator_, m.koopman_operator_)
        np.testing.assert_array_equal(m2.gram_, m.gram_)
        np.testing.assert_array_equal(
            m2.predict(xs[0][:5], us[0][:5]), m.predict(xs[0][:5], us[0][:5])
        )
        assert len(m2.X_train_) == len(xs)
    acc = kf.GramAccumulator(kf.EDMDc(kf.Polynomial(2)), 2, 1).add(xs[:3], us[:3])
    acc2 = pickle.loads(pickle.dumps(acc)).add(xs[3:], us[3:])
    np.testing.assert_allclose(
        acc2.to_model().koopman_operator_, fitted.koopman_operator_, rtol=1e-10, atol=1e-12
    )
    noise = pickle.loads(pickle.dumps(kf.GaussianNoise([0.1, 0.0], [0.2, 0.3])))
    np.testing.assert_allclose(noise.covariance, np.diag([0.04, 0.09]), rtol=1e-15)


# -- threads ---------------------------------------------------------------------------------------
def _in_threads(f, n=8):
    out, errors = [None] * n, []
    barrier = threading.Barrier(n)

    def run(i):
        try:
            barrier.wait()
            out[i] = f(i)
        except BaseException as e:  # noqa: BLE001 - reported below
            errors.append(e)

    ts = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    assert not errors, errors
    return out


def test_one_online_estimator_serves_many_threads(fitted, trajs):
    xs, us = trajs
    s = kf.NoiseSensitivity(
        fitted, kf.UniformNoise(0.0, 0.02), estimator="second_order", n_samples=8, random_state=0
    )
    est = s.online()
    X, U = np.vstack(xs)[:400], np.vstack(us)[:400]
    ref_batch = est.step_batch(X, U)
    ref_steps = [est.step(x, u) for x, u in zip(X[:50], U[:50], strict=True)]
    ref_corr = [est.corrected(x, u) for x, u in zip(X[:50], U[:50], strict=True)]

    def work(i):
        b = est.step_batch(X, U)
        steps = [est.step(x, u) for x, u in zip(X[:50], U[:50], strict=True)]
        corr = [est.corrected(x, u) for x, u in zip(X[:50], U[:50], strict=True)]
        return b, steps, corr

    for b, steps, corr in _in_threads(work):
        for a, r in zip(b, ref_batch, strict=True):
            np.testing.assert_array_equal(a, r)
        for a, r in zip(steps, ref_steps, strict=True):
            for ai, ri in zip(a, r, strict=True):
                np.testing.assert_array_equal(ai, ri)
        for a, r in zip(corr, ref_corr, strict=True):
            np.testing.assert_array_equal(a, r)


def test_one_accumulator_takes_adds_from_many_threads(trajs):
    xs, us = trajs
    template = kf.EDMDc(kf.Polynomial(2))
    single = kf.GramAccumulator(template, 2, 1)
    for k in range(8):
        single.add(xs[k % len(xs)], us[k % len(us)])
    shared = kf.GramAccumulator(template, 2, 1)
    _in_threads(lambda i: shared.add(xs[i % len(xs)], us[i % len(us)]))
    assert shared.n_pairs == single.n_pairs
    # the same sums, added in another order: equal to rounding
    np.testing.assert_allclose(
        shared.to_model().koopman_operator_,
        single.to_model().koopman_operator_,
        rtol=1e-10,
        atol=1e-12,
    )
    with pytest.raises(kf.KoopfastError, match="with itself"):
        shared.merge(shared)
