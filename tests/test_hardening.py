"""Issue 9's reproducers through the Python API, one regression test each: bounded resources,
no silent wrong numbers, one exception family with messages that name the argument."""

from __future__ import annotations

import time

import koopfast as kf
import numpy as np
import pytest
from koopfast.systems import collect_vanderpol


@pytest.fixture(scope="module")
def vdp():
    X, U = collect_vanderpol(400, rng=3)
    model = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
    return X, U, model


def _quick(f, seconds=5.0):
    t0 = time.perf_counter()
    out = f()
    assert time.perf_counter() - t0 < seconds
    return out


# -- resource guard ------------------------------------------------------------------------------
def test_huge_dictionary_is_refused_before_allocating():
    rng = np.random.default_rng(0)
    # nz = 61, Polynomial(3): Q = 41,664 (was OOM-killed at 24 GB)
    with pytest.raises(kf.ResourceLimitError, match=r"Q = 41664.*memory limit"):
        _quick(lambda: kf.EDMDc().fit(rng.random((50, 60)), rng.random((50, 1))))
    # Polynomial(40) on nz = 3: Q = 12,341 (was an "internal error")
    X, U = collect_vanderpol(50, rng=1)
    with pytest.raises(kf.ResourceLimitError, match=r"Q = 12341"):
        _quick(lambda: kf.EDMDc(kf.Polynomial(40)).fit(X, U))


def test_memory_limit_is_configurable(vdp):
    X, U, _ = vdp
    before = kf.memory_limit()
    try:
        kf.set_memory_limit("64K")
        assert kf.memory_limit() == 64 * 1024
        with pytest.raises(kf.ResourceLimitError, match="memory limit of 64.0 KiB"):
            kf.EDMDc(kf.Polynomial(5)).fit(X, U)
        with pytest.raises(kf.KoopfastError, match="not a size"):
            kf.set_memory_limit("lots")
        with pytest.raises(TypeError):
            kf.set_memory_limit(1.5)
    finally:
        kf.set_memory_limit(before)
    assert kf.memory_limit() == before
    kf.EDMDc(kf.Polynomial(5)).fit(X, U)


def test_sample_counts_are_integers_in_range(vdp):
    _, _, model = vdp
    noise = kf.UniformNoise(0.0, 0.01)
    with pytest.raises(TypeError, match="n_samples must be an integer"):
        kf.NoiseSensitivity(model, noise, n_samples=1e9)
    # The range is the core's (SensitivityOptions::validate), checked before any draw.
    with pytest.raises(kf.KoopfastError, match="n_samples must be at most 100000"):
        kf.NoiseSensitivity(model, noise, n_samples=10**9)


# -- long horizons -------------------------------------------------------------------------------
def test_long_horizons_take_bounded_time_and_memory(vdp):
    X, U, model = vdp
    s = kf.NoiseSensitivity(model, kf.UniformNoise(0.0, 0.01), estimator="second_order")
    for method, horizon in (("direct", 10**7), ("modal", 2**32 + 2), ("direct", 2**32 + 2)):
        try:
            e = _quick(lambda m=method, h=horizon: s.prediction_error(X[:3], U[:3], m, None, h))
        except kf.NumericalError as err:  # overflow of K^n is reported, not returned as inf
            assert "horizon" in str(err)
        else:
            assert np.all(np.isfinite(e))
    with pytest.raises(kf.KoopfastError, match="horizon must be a positive integer"):
        s.error_matrix(horizon=2**64)


# -- merge identity ------------------------------------------------------------------------------
def test_accumulators_of_different_dictionaries_do_not_merge(vdp):
    X, U, _ = vdp
    a = kf.GramAccumulator(kf.EDMDc(kf.Polynomial(2)), 2, 1).add(X, U)  # Q = 10
    centers = np.random.default_rng(0).uniform(-1, 1, (6, 3))
    b = kf.GramAccumulator(kf.EDMDc(kf.RadialBasis(centers, kind="gaussian")), 2, 1).add(X, U)
    with pytest.raises(kf.KoopfastError, match="dictionary"):
        a.merge(b)
    with pytest.raises(kf.KoopfastError, match="with itself"):
        a.merge(a)


# -- no silent non-finite results ------------------------------------------------------------------
def test_non_finite_outputs_are_errors(vdp):
    _, _, model = vdp
    far = np.array([1e200, 1e200])
    with pytest.raises(kf.NonFiniteError):
        model.predict(far, [0.0])
    est = kf.NoiseSensitivity(model, kf.UniformNoise(0.0, 0.01)).online()
    with pytest.raises(kf.NonFiniteError):
        est.step(far, [0.0])
    with pytest.raises(kf.NonFiniteError):
        model.simulate([1e120, 1e120], np.zeros((3, 1)))


def test_paper_tensors_refuse_repeated_eigenvalues(vdp):
    _, _, model = vdp
    q = model.n_features_
    rng = np.random.default_rng(0)
    P = np.eye(q) + 0.1 * rng.standard_normal((q, q))
    d = np.linspace(0.9, -0.5, q)
    d[3] = d[2]
    m2 = model.with_koopman_operator(P @ np.diag(d) @ np.linalg.inv(P))
    s = kf.NoiseSensitivity(m2, kf.UniformNoise(0.0, 0.01), estimator="second_order")
    with pytest.raises(kf.NearRepeatedEigenvaluesError):
        s.eigen_tensors()


def test_operator_cannot_be_edited_into_a_stale_spectrum(vdp):
    _, _, model = vdp
    with pytest.raises(ValueError, match="read-only"):
        model.koopman_operator_[0, 0] += 1.0


# -- one exception family with messages that name the argument ---------------------------------
@pytest.mark.parametrize(
    "make,exc,match",
    [
        (lambda: kf.EDMDc(kf.Polynomial(2**70)), kf.KoopfastError, "degree"),
        (lambda: kf.EDMDc(kf.Trigonometric(angles=[2**64])), kf.KoopfastError, "angles"),
        (lambda: kf.EDMDc(kf.Polynomial(2), rcond=None), kf.KoopfastError, "rcond"),
        (
            lambda: kf.EDMDc(kf.CustomDictionary(lambda Z: Z)),
            TypeError,
            "must return a tuple",
        ),
        (
            lambda: kf.EDMDc(
                kf.CustomDictionary(
                    lambda Z: (np.hstack([np.ones((len(Z), 1)), Z]), np.zeros((len(Z), 4, 3))),
                    selection=[-1, 2, 3],
                )
            ),
            kf.KoopfastError,
            "selection",
        ),
    ],
    ids=["degree-2**70", "angle-2**64", "rcond-None", "bare-array", "negative-selection"],
)
def test_bad_hyperparameters_name_themselves(make, exc, match, vdp):
    X, U, _ = vdp
    with pytest.raises(exc, match=match):
        make().fit(X, U)


def test_bad_sensitivity_options_name_themselves(vdp):
    _, _, model = vdp
    noise = kf.UniformNoise(0.0, 0.01)
    s = kf.NoiseSensitivity(model, noise, estimator="second_order", n_samples=2)
    with pytest.raises(TypeError, match="n_modes"):
        s.error_matrix("modal", n_modes=2.5)
    with pytest.raises(kf.KoopfastError, match="n_modes needs method='modal'"):
        s.error_matrix("direct", n_modes=3)
    with pytest.raises(kf.KoopfastError, match="gap_tol"):
        kf.NoiseSensitivity(model, noise, gap_tol=-1.0)
    # a numpy Generator is a valid random_state
    g = kf.NoiseSensitivity(
        model, noise, "second_order", n_samples=2, random_state=np.random.default_rng(1)
    )
    assert g.ensemble_.shape[0] == 2
