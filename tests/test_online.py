"""The per-step online estimator against the offline model and NoiseSensitivity."""

from __future__ import annotations

import warnings

import koopfast as kf
import numpy as np
import pytest


@pytest.fixture(scope="module", params=["poly3", "trig", "gaussian"])
def sens(request, vdp_trajs):
    from conftest import CASES

    xs, us = vdp_trajs
    m = kf.EDMDc(CASES[request.param][0]).fit(xs, us)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kf.RankChangeWarning)
        return kf.NoiseSensitivity(
            m,
            kf.paper_uniform(0.2, np.abs(xs[0][0])),
            estimator="second_order",
            n_samples=24,
            random_state=3,
        )


def _close(a, b):
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12 * max(1.0, np.abs(b).max()))


def test_step_equals_offline(sens, test_points):
    m = sens.model
    est = sens.online()
    assert isinstance(est, kf.OnlineEstimator)
    assert est.n_samples == 24
    x, u = test_points
    for i in range(5):
        pred, err, std = est.step(x[i], u[i])
        assert pred.shape == err.shape == std.shape == (2,)
        _close(pred, m.predict(x[i], u[i]))
        _close(err, sens.prediction_error(x[i], u[i]))
        _close(std, sens.prediction_std(x[i], u[i]))


def test_step_batch_equals_repeated_step(sens, test_points):
    est = sens.online()
    x, u = test_points
    pred, err, std = est.step_batch(x, u)
    assert pred.shape == err.shape == std.shape == (len(x), 2)
    for i in range(len(x)):
        p, e, s = est.step(x[i], u[i])
        _close(pred[i], p)
        _close(err[i], e)
        _close(std[i], s)
    _close(pred, sens.model.predict(x, u))


def test_short_inputs_are_copied_long_ones_borrowed_with_equal_results(sens):
    """Arrays of at most 64 values are copied in (and a step's outputs made numpy-owned), longer
    ones borrowed: on either side of that size the batch equals the steps one by one, and
    writing into the inputs afterwards changes nothing returned."""
    est = sens.online()
    rng = np.random.default_rng(5)
    x, u = rng.uniform(-0.9, 0.9, (40, 2)), rng.uniform(-0.9, 0.9, (40, 1))
    for n in (21, 32, 33, 40):  # x holds 42, 64, 66 and 80 values
        xb, ub = x[:n].copy(), u[:n].copy()
        pred, err, std = est.step_batch(xb, ub)
        want = [est.step(xb[i], ub[i]) for i in range(n)]
        xb[:] = 7.0
        ub[:] = 7.0
        for got, k in ((pred, 0), (err, 1), (std, 2)):
            np.testing.assert_array_equal(got, np.stack([w[k] for w in want]))
    outs = est.step(x[0], u[0])
    for a in outs:
        assert a.flags.owndata and a.base is None and a.flags.writeable
    # A control step's fast path (both arrays aligned contiguous float64 of the right length)
    # and the general one (read-only, byte-swapped, strided, lists) agree bit for bit.
    ro = x[0].copy()
    ro.setflags(write=False)
    for xi, ui in (
        (ro, u[0]),
        (x[0].astype(">f8"), u[0]),
        (np.repeat(x[0], 2)[::2], u[0]),
        (list(x[0]), list(u[0])),
    ):
        for got, want in zip(est.step(xi, ui), outs, strict=True):
            np.testing.assert_array_equal(got, want)
    with pytest.raises(kf.ShapeError, match="x must be"):
        est.step(np.zeros(3), u[0])
    with pytest.raises(kf.ShapeError, match="u must be"):
        est.step(x[0], np.zeros(2))
    np.testing.assert_array_equal(est.corrected(x[0], u[0]), est.corrected(list(x[0]), [u[0, 0]]))


def test_corrected(sens, test_points):
    est = sens.online()
    x, u = test_points
    for i in range(3):
        pred, err, _ = est.step(x[i], u[i])
        _close(est.corrected(x[i], u[i]), pred - err)
        _close(est.corrected(x[i], u[i]), sens.corrected_model().predict(x[i], u[i]))


def test_outputs_all(sens, test_points):
    m = sens.model
    est = sens.online(outputs="all")
    x, u = test_points
    pred, err, std = est.step(x[0], u[0])
    assert pred.shape == err.shape == std.shape == (3,)
    _close(pred, m.predict_lifted(x[0], u[0]))
    _close(pred[2:], m.predict_input(x[0], u[0]))
    _close(err, m.transform(x[0], u[0]) @ sens.error_matrix())
    psi = m.transform(x[0], u[0])
    ens = np.einsum("q,sqk->sk", psi, sens.ensemble_)
    _close(std, np.sqrt(np.mean(ens**2, axis=0)))
    pb, eb, sb = est.step_batch(x, u)
    assert pb.shape == (len(x), 3)


def test_modal_truncated_online(sens, test_points):
    m = sens.model
    est = sens.online(method="modal", n_modes=4)
    x, u = test_points
    _, err, _ = est.step(x[1], u[1])
    _close(err, sens.prediction_error(x[1], u[1], method="modal", n_modes=4))
    assert m.n_features_ > 4


@pytest.mark.parametrize(
    "band",
    [{"estimator": "second_order", "n_samples": 0}, {"n_blocks": 1}],
    ids=["expansion", "dec"],
)
def test_no_samples(vdp_one, band):
    X, U = vdp_one
    m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kf.RankChangeWarning)
        s = kf.NoiseSensitivity(m, kf.UniformNoise(0.0, 0.01), **band)
    assert s.band_ == "none"
    pred, err, std = s.online().step(X[3], U[3])
    np.testing.assert_array_equal(std, 0.0)
    _close(pred, m.predict(X[3], U[3]))


def test_custom_dictionary_is_refused(vdp_one):
    import reference as ref

    X, U = vdp_one
    d = kf.CustomDictionary(lambda Z: (ref.polynomial(Z, 2), ref.polynomial_jacobian(Z, 2)))
    m = kf.EDMDc(d).fit(X, U)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kf.RankChangeWarning)
        s = kf.NoiseSensitivity(m, kf.UniformNoise(0.0, 0.01), estimator="first_order", n_samples=0)
    with pytest.raises(kf.KoopfastError, match="built-in"):
        s.online()
