"""The measurement-noise estimator (issue 14): against the numpy transcription, against the truth
over seeds on Van der Pol, Duffing and the robot (two shapes, a noise-free coordinate), the
white-noise diagnostic, the mergeable pass, bad inputs, and the noise tolerance of the band.

Run: PYTHONPATH=python python3 -m pytest -q tests/test_noise_estimate.py
"""

from __future__ import annotations

import pickle
import warnings

import koopfast as kf
import numpy as np
import pytest
import reference.noise_estimate as rn
from koopfast.systems import collect_rosbot, collect_vanderpol


def duffing(n: int, rng: np.random.Generator, ts: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """A forced Duffing oscillator ``x1' = x2, x2' = -0.2 x2 + x1 - x1^3 + u`` (RK4, input held),
    ``u ~ U[-1, 1]`` per step: states (n + 1, 2), inputs (n + 1, 1)."""

    def f(x, u):
        return np.array([x[1], -0.2 * x[1] + x[0] - x[0] ** 3 + u])

    U = rng.uniform(-1, 1, size=(n + 1, 1))
    X = np.empty((n + 1, 2))
    X[0] = rng.uniform(-1.5, 1.5, size=2)
    for t in range(n):
        x, u = X[t], U[t, 0]
        k1 = f(x, u)
        k2 = f(x + ts / 2 * k1, u)
        k3 = f(x + ts / 2 * k2, u)
        k4 = f(x + ts * k3, u)
        X[t + 1] = x + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return X, U


def _quiet(fn, *a, **k):
    with warnings.catch_warnings():
        warnings.simplefilter("error", kf.WhiteNoiseWarning)
        return fn(*a, **k)


# -- against the numpy transcription -------------------------------------------------------------
@pytest.mark.parametrize("order", [2, 3, 4])
def test_matches_numpy_transcription(order):
    rng = np.random.default_rng(order)
    lens = [300, order + 1, 450, 2]  # two trajectories too short: skipped by both
    xs = [np.cumsum(rng.normal(size=(n, 3)), axis=0) * 0.01 + rng.normal(size=(n, 3)) for n in lens]
    us = [rng.normal(size=(n, 2)) for n in lens]
    for shape, kurt in (("gaussian", 0.0), ("uniform", -1.2)):
        e = kf.estimate_noise(xs, us, shape=shape, order=order)
        np.testing.assert_allclose(e.variance, rn.residual_variance(xs, us, order), rtol=1e-10)
        np.testing.assert_allclose(
            e.variance_next_order, rn.residual_variance(xs, us, order + 1), rtol=1e-10
        )
        n = sum(x.shape[0] - order for x in xs if x.shape[0] >= order + 2)
        assert e.n_differences == n and e.n_short == 2 and e.n_trajectories == 4
        want = 0.5 * rn.relative_variance_error(n - (1 + order * 2), order, kurt)
        assert e.relative_std_error == pytest.approx(want, rel=1e-10)
        np.testing.assert_allclose(e.std_error, e.std * want, rtol=1e-10)
        np.testing.assert_allclose(
            e.lag_correlation, rn.residual_lag_correlation(xs, us, order), rtol=1e-8
        )
        r1, se = rn.white_lag_correlation(order, n - (1 + order * 2))
        assert e.lag_correlation_white == pytest.approx(r1, rel=1e-12)
        assert e.lag_correlation_error == pytest.approx(se, rel=1e-10)


def test_no_inputs_matches_numpy():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(500, 2))
    e = kf.estimate_noise(x)
    np.testing.assert_allclose(e.variance, rn.residual_variance([x], [np.zeros((500, 0))], 3))


def test_model_is_usable_as_noise():
    rng = np.random.default_rng(0)
    x = rng.normal(0.0, [0.1, 0.3], size=(4000, 2))
    for shape, cls in (("gaussian", kf.GaussianNoise), ("uniform", kf.UniformNoise)):
        e = kf.estimate_noise(x, mean=[0.5, -1.0], shape=shape)
        assert isinstance(e.model, cls)
        np.testing.assert_allclose(e.mean, [0.5, -1.0])
        np.testing.assert_allclose(np.diag(e.covariance), e.variance, rtol=1e-12)
        assert e.sample(7, 1).shape == (7, 2)
        y = kf.add_noise(x, e, 3)
        assert y.shape == x.shape
        assert pickle.loads(pickle.dumps(e)).std.tolist() == e.std.tolist()


# -- the streaming, mergeable pass ---------------------------------------------------------------
def test_chunks_merge_to_the_whole():
    rng = np.random.default_rng(1)
    xs = [rng.normal(size=(n, 2)) for n in (200, 333, 90)]
    us = [rng.normal(size=(n, 1)) for n in (200, 333, 90)]
    whole = kf.estimate_noise(xs, us)
    a = kf.NoiseAccumulator(2, 1).add(xs[0], us[0])
    b = kf.NoiseAccumulator(2, 1).add(xs[1:], us[1:])
    b = pickle.loads(pickle.dumps(b))
    merged = a.merge(b).estimate()
    np.testing.assert_allclose(merged.variance, whole.variance, rtol=1e-12)
    assert merged.n_differences == whole.n_differences
    with pytest.raises(kf.ShapeError):
        a.merge(kf.NoiseAccumulator(3, 1))
    with pytest.raises(kf.KoopfastError, match="itself"):
        a.merge(a)


# -- against the truth over seeds ----------------------------------------------------------------
@pytest.mark.parametrize("seed", range(4))
def test_vanderpol_uniform_noise_over_seeds(seed):
    rng = np.random.default_rng(seed)
    X, U = collect_vanderpol(20_000, rng)
    noise = kf.paper_uniform(0.2, np.abs(X[0]))
    Xn = kf.add_noise(X, noise, rng)
    e = _quiet(kf.estimate_noise, Xn, U, mean=noise.mean, shape="uniform")
    true_std = np.sqrt(np.diag(noise.covariance))
    z = (e.std - true_std) / e.std_error
    assert np.all(np.abs(z) < 4.5), z  # the standard error describes the spread
    assert np.all(np.abs(e.std / true_std - 1) < 0.03)
    assert e.white.all()


def test_vanderpol_standard_error_is_calibrated():
    """Over 12 noise draws on one trajectory the std's z-scores have unit spread."""
    X, U = collect_vanderpol(10_000, np.random.default_rng(0))
    noise = kf.paper_uniform(0.2, np.abs(X[0]))
    true_std = np.sqrt(np.diag(noise.covariance))
    zs = []
    for s in range(12):
        e = _quiet(kf.estimate_noise, kf.add_noise(X, noise, 100 + s), U, shape="uniform")
        zs.append((e.std - true_std) / e.std_error)
    zs = np.array(zs)
    assert 0.6 < zs.std() < 1.5 and abs(zs.mean()) < 1.0, zs


@pytest.mark.parametrize("seed", range(3))
def test_duffing_gaussian_noise_and_noise_free_coordinate(seed):
    rng = np.random.default_rng(10 + seed)
    X, U = duffing(15_000, rng)
    sigma = 0.02
    Xn = X.copy()
    Xn[:, 0] += rng.normal(0, sigma, size=X.shape[0])  # x2 is measured exactly
    e = _quiet(kf.estimate_noise, Xn, U)
    assert abs(e.std[0] / sigma - 1) < 4.5 * e.relative_std_error + 0.005
    assert e.std[1] < 0.01 * sigma  # the noise-free, input-driven coordinate: near zero
    with pytest.warns(kf.WhiteNoiseWarning, match="column 1"):
        e_plain = kf.estimate_noise(Xn)  # without the inputs the driven x2 looks noisy...
    # ... and the diagnostic flags it
    assert e_plain.std[1] > 10 * e.std[1]


def test_robot_heading_noise_free():
    xs, us = collect_rosbot(4, 300, 3)
    rng = np.random.default_rng(4)
    c, scale = 0.5, 2.0
    noise = kf.UniformNoise([0, 0, 0], [c * scale, c * scale, 0])
    xn = kf.add_noise(xs, noise, rng)
    e = kf.estimate_noise(xn, us, shape="uniform")
    true_std = c * scale / np.sqrt(12)
    assert np.all(np.abs(e.std[:2] / true_std - 1) < 0.1)
    assert e.std[2] < 0.1 * e.std[0]


# -- the white-noise diagnostic ------------------------------------------------------------------
@pytest.mark.parametrize("phi", [0.3, 0.7, -0.5])
def test_coloured_noise_warns(phi):
    rng = np.random.default_rng(2)
    X, U = collect_vanderpol(20_000, rng)
    e = rng.normal(size=X.shape)
    for t in range(1, e.shape[0]):  # AR(1)
        e[t] = phi * e[t - 1] + np.sqrt(1 - phi**2) * e[t]
    with pytest.warns(kf.WhiteNoiseWarning, match="does not look white"):
        est = kf.estimate_noise(X + 0.01 * e, U)
    assert not est.white.any()


def test_white_noise_lag_correlation_is_calibrated():
    X, U = collect_vanderpol(20_000, np.random.default_rng(3))
    zs = []
    for s in range(6):
        e = _quiet(kf.estimate_noise, kf.add_noise(X, kf.GaussianNoise(0, 0.01), s), U)
        zs.append((e.lag_correlation - e.lag_correlation_white) / e.lag_correlation_error)
    assert np.all(np.abs(zs) < 4.5) and 0.4 < np.std(zs) < 1.8, zs


def test_coarse_sampling_warns():
    t = np.arange(5000.0)
    x = np.column_stack([np.sin(0.9 * t), np.cos(1.3 * t)])  # far from smooth at this rate
    x += np.random.default_rng(0).normal(0, 0.05, size=x.shape)
    with pytest.warns(kf.WhiteNoiseWarning):
        kf.estimate_noise(x)


# -- bad inputs ----------------------------------------------------------------------------------
def test_bad_inputs():
    rng = np.random.default_rng(0)
    x, u = rng.normal(size=(100, 2)), rng.normal(size=(100, 1))
    with pytest.raises(kf.NotEnoughDataError, match="too short"):
        kf.estimate_noise([x[:4], x[:3]], [u[:4], u[:3]])
    bad = x.copy()
    bad[5, 1] = np.nan
    with pytest.raises(kf.NonFiniteError):
        kf.estimate_noise(bad, u)
    const = x.copy()
    const[:, 1] = 3.0
    with pytest.raises(kf.KoopfastError, match="column 1 is constant"):
        kf.estimate_noise(const, u)
    with pytest.raises(kf.ShapeError, match="snapshots"):
        kf.estimate_noise(x, u[:-1])
    with pytest.raises(kf.KoopfastError, match="shape must be"):
        kf.estimate_noise(x, u, shape="laplace")
    with pytest.raises(kf.KoopfastError, match="order"):
        kf.estimate_noise(x, u, order=0)
    with pytest.raises(kf.ShapeError, match="mean"):
        kf.estimate_noise(x, u, mean=[0.0, 0.0, 0.0])
    with pytest.raises(kf.NonFiniteError, match="mean"):
        kf.estimate_noise(x, u, mean=np.nan)


# -- noise="estimate" and the noise tolerance ----------------------------------------------------
def _vdp(seed: int, n: int = 20_000, c: float = 0.2):
    rng = np.random.default_rng(seed)
    X, U = collect_vanderpol(n, rng)
    Xt, Ut = collect_vanderpol(50, rng)
    noise = kf.paper_uniform(c, np.abs(X[0]))
    Xn = kf.add_noise(X, noise, rng)
    return X, U, Xn, Xt[:-1], Ut[:-1], noise


def test_estimate_keyword_in_estimators():
    X, U, Xn, xt, ut, _ = _vdp(0, 5000)
    est = kf.estimate_noise(Xn, U)
    model = kf.EDMDc(kf.Polynomial(3)).fit(Xn, U)
    s = kf.NoiseSensitivity(model, "estimate")
    assert isinstance(s.noise_, kf.EstimatedNoise)
    np.testing.assert_allclose(s.noise_.std, est.std)
    assert s.noise_tolerance_ == est.relative_std_error
    ref = kf.NoiseSensitivity(model, est.model, noise_tolerance=est.relative_std_error)
    np.testing.assert_allclose(s.prediction_std(xt, ut), ref.prediction_std(xt, ut), rtol=1e-12)
    d = kf.DeconvolvedEDMDc(kf.Polynomial(3), "estimate").fit(Xn, U)
    d_ref = kf.DeconvolvedEDMDc(kf.Polynomial(3), est).fit(Xn, U)
    np.testing.assert_allclose(d.koopman_operator_, d_ref.koopman_operator_, rtol=1e-12)
    assert isinstance(d.noise_, kf.EstimatedNoise)
    with pytest.raises(kf.KoopfastError, match="on_inputs"):
        kf.NoiseSensitivity(model, "estimate", on_inputs=True)
    with pytest.raises(kf.KoopfastError, match="'estimate'"):
        kf.NoiseSensitivity(model, "guess")
    with pytest.raises(kf.KoopfastError, match="noise_tolerance"):
        kf.NoiseSensitivity(model, est, noise_tolerance=-0.1)


@pytest.mark.parametrize("estimator", ["deconvolved", "second_order"])
def test_tolerance_adds_the_scale_derivative(estimator):
    """std^2 with the tolerance = std^2 + (tol Psi dD/dlog s)^2, dD by a numpy central difference
    of two estimates at the scaled noise."""
    X, U, Xn, xt, ut, noise = _vdp(1, 4000)
    model = kf.EDMDc(kf.Polynomial(3)).fit(Xn, U)
    kw = {"estimator": estimator, "n_samples": 8, "random_state": 0}
    base = kf.NoiseSensitivity(model, noise, **kw)
    tol = 0.1
    wide = kf.NoiseSensitivity(model, noise, noise_tolerance=tol, **kw)
    h = 0.05

    def err(f):
        scaled = kf.UniformNoise(noise.low * f, noise.high * f)
        return kf.NoiseSensitivity(model, scaled, estimator=estimator, n_samples=0)

    deriv = (err(1 + h).prediction_error(xt, ut) - err(1 - h).prediction_error(xt, ut)) / (2 * h)
    want = np.sqrt(base.prediction_std(xt, ut) ** 2 + (tol * deriv) ** 2)
    np.testing.assert_allclose(wide.prediction_std(xt, ut), want, rtol=1e-8)
    np.testing.assert_allclose(wide.prediction_error(xt, ut), base.prediction_error(xt, ut))
    if estimator == "deconvolved":
        online = wide.online()
        for x, u, s in zip(xt[:5], ut[:5], want[:5], strict=True):
            np.testing.assert_allclose(online.step(x, u)[2], s, rtol=1e-8)


def test_tolerance_band_coverage_over_seeds():
    """Amplitude given 10 % too high: the +-2 std band with noise_tolerance=0.1 covers the true
    error at (nearly) the nominal rate over seeds, and more than without the tolerance."""
    cov_tol, cov_plain = [], []
    for seed in range(3):
        X, U, Xn, xt, ut, noise = _vdp(20 + seed, 20_000)
        clean = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
        model = kf.EDMDc(kf.Polynomial(3)).fit(Xn, U)
        true = model.predict(xt, ut) - clean.predict(xt, ut)
        wrong = kf.UniformNoise(noise.low * 1.1, noise.high * 1.1)
        for tol, out in ((0.1, cov_tol), (0.0, cov_plain)):
            s = kf.NoiseSensitivity(model, wrong, noise_tolerance=tol)
            miss = np.abs(true - s.prediction_error(xt, ut))
            out.append(np.mean(miss <= 2 * s.prediction_std(xt, ut)))
    assert np.mean(cov_tol) >= 0.85, cov_tol
    assert np.mean(cov_tol) > np.mean(cov_plain), (cov_tol, cov_plain)


def test_with_noise_tolerance_equals_the_constructor():
    X, U, Xn, xt, ut, noise = _vdp(2, 3000)
    model = kf.EDMDc(kf.Polynomial(3)).fit(Xn, U)
    base = kf.NoiseSensitivity(model, noise)
    wide = base.with_noise_tolerance(0.2)
    ref = kf.NoiseSensitivity(model, noise, noise_tolerance=0.2)
    np.testing.assert_allclose(wide.prediction_std(xt, ut), ref.prediction_std(xt, ut), rtol=1e-12)
    np.testing.assert_allclose(
        base.with_noise_tolerance(0).prediction_std(xt, ut), base.prediction_std(xt, ut)
    )
    assert wide.noise_tolerance_ == 0.2 and base.noise_tolerance_ == 0.0
