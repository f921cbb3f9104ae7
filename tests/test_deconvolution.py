"""The deconvolved estimator through the Python API: the default of NoiseSensitivity, its
fallback, the jackknife band in the online estimator, DeconvolvedEDMDc and its accumulator,
against independent computations (explicit leave-one-block-out refits, Monte Carlo, refits on
clean data)."""

from __future__ import annotations

import pickle
import warnings

import koopfast as kf
import numpy as np
import pytest
import reference.deconvolution as rd
from koopfast.systems import VanderPol, collect_vanderpol


def _vdp(M, c, seed):
    rng = np.random.default_rng(seed)
    X, U = collect_vanderpol(M, rng)
    noise = kf.paper_uniform(c, np.abs(X[0]) + 0.2)
    Xn = kf.add_noise(X, noise, rng)
    return X, U, Xn, noise


@pytest.fixture(scope="module")
def case():
    X, U, Xn, noise = _vdp(4000, 0.2, 3)
    clean = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
    noisy = kf.EDMDc(kf.Polynomial(3)).fit(Xn, U)
    return X, U, Xn, noise, clean, noisy


def test_default_estimator_is_deconvolved_with_a_jackknife_band(case):
    X, U, Xn, noise, clean, noisy = case
    s = kf.NoiseSensitivity(noisy, noise)
    assert s.estimator_ == "deconvolved" and s.fallback_reason_ is None
    assert s.band_ == "jackknife" and s.ensemble_.shape == (20, noisy.n_features_, 3)
    dec = kf.DeconvolvedEDMDc(kf.Polynomial(3), noise).fit(Xn, U)
    np.testing.assert_array_equal(s.clean_koopman_, dec.koopman_operator_)
    np.testing.assert_allclose(
        s.delta_koopman_, noisy.koopman_operator_ - dec.koopman_operator_, rtol=0, atol=1e-15
    )
    np.testing.assert_array_equal(s.corrected_model().koopman_operator_, dec.koopman_operator_)
    assert s.deconvolution_.n_pairs == len(X) - 1


def test_jackknife_std_is_the_spread_of_explicit_leave_one_block_out_refits(case):
    X, U, Xn, noise, clean, noisy = case
    J = 5
    s = kf.NoiseSensitivity(noisy, noise, n_blocks=J)
    M = len(X) - 1
    Xt, Ut = X[:40], U[:40]
    preds = []
    for j in range(J):
        lo, hi = -(-j * M // J), -(-(j + 1) * M // J)  # pairs lo..hi-1 are block j
        parts = [(Xn[: lo + 1], U[: lo + 1]), (Xn[hi:], U[hi:])]
        parts = [p for p in parts if len(p[0]) >= 2]
        refit = kf.DeconvolvedEDMDc(kf.Polynomial(3), noise, n_blocks=1).fit(
            [p[0] for p in parts], [p[1] for p in parts]
        )
        preds.append(refit.predict(Xt, Ut))
    preds = np.array(preds)
    std = np.sqrt((J - 1) / J * ((preds - preds.mean(0)) ** 2).sum(0))
    np.testing.assert_allclose(s.prediction_std(Xt, Ut), std, rtol=1e-8, atol=1e-14)
    _, _, sd = s.online().step_batch(Xt, Ut)
    np.testing.assert_allclose(sd, std, rtol=1e-8, atol=1e-14)


def test_online_step_equals_the_offline_estimate(case):
    X, U, Xn, noise, clean, noisy = case
    s = kf.NoiseSensitivity(noisy, noise)
    est = s.online()
    for k in (0, 17, 300):
        pred, err, std = est.step(X[k], U[k])
        np.testing.assert_allclose(pred, noisy.predict(X[k], U[k]), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(err, s.prediction_error(X[k], U[k]), rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(std, s.prediction_std(X[k], U[k]), rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(
            est.corrected(X[k], U[k]),
            s.corrected_model().predict(X[k], U[k]),
            rtol=1e-9,
            atol=1e-13,
        )


def test_deconvolved_estimate_beats_second_order_at_large_M():
    """Several noise draws: the deconvolved estimate explains the true error better than the
    truncated second-order series at M = 5e4, c = 0.2 (method.md's table: 0.018 vs 0.11 at 2e4)."""
    ratios = {"deconvolved": [], "second_order": []}
    for seed in range(4):
        X, U, Xn, noise = _vdp(50_000, 0.2, 100 + seed)
        clean = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
        noisy = kf.EDMDc(kf.Polynomial(3)).fit(Xn, U)
        rng = np.random.default_rng(seed)
        Ut = rng.uniform(-1, 1, (50, 1))
        Xt = VanderPol().simulate(rng.uniform(-1, 1, 2), Ut)[:-1]
        true = noisy.predict(Xt, Ut) - clean.predict(Xt, Ut)
        for est in ratios:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", kf.RankChangeWarning)
                s = kf.NoiseSensitivity(noisy, noise, estimator=est, n_samples=0)
            e = s.prediction_error(Xt, Ut)
            ratios[est].append(np.mean((e - true) ** 2) / np.mean(true**2))
    assert np.mean(ratios["deconvolved"]) < 0.1
    assert np.mean(ratios["deconvolved"]) < np.mean(ratios["second_order"])


def test_unsupported_dictionaries_fall_back_with_a_warning_naming_the_reason(case):
    X, U, Xn, noise, clean, noisy = case
    tps = kf.EDMDc(kf.RadialBasis(np.zeros((2, 3)), kind="thin_plate")).fit(Xn, U)
    with pytest.warns(kf.DeconvolutionWarning, match="thin"):
        s = kf.NoiseSensitivity(tps, noise)
    assert s.estimator_ == "second_order" and "thin" in s.fallback_reason_
    assert s.band_ == "ensemble"
    with pytest.raises(kf.UnsupportedError, match="thin"):
        kf.DeconvolvedEDMDc(kf.RadialBasis(np.zeros((2, 3))), noise).fit(Xn, U)
    # uniform noise of width 2 pi has phi(1) = 0: sin/cos of that coordinate cannot be corrected
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kf.RankWarning)
        trig = kf.EDMDc(kf.Trigonometric(angles=[0])).fit(Xn, U)
    with pytest.warns(kf.DeconvolutionWarning, match="characteristic"):
        kf.NoiseSensitivity(trig, kf.UniformNoise(0.0, 2 * np.pi))
    with pytest.raises(kf.UnsupportedError):
        kf.DeconvolvedEDMDc(kf.CustomDictionary(lambda Z: (Z, Z)), noise).fit(Xn, U)


def test_accumulator_chunks_merge_to_the_whole_and_pickle(case):
    X, U, Xn, noise, clean, noisy = case
    template = kf.DeconvolvedEDMDc(kf.Polynomial(3), noise)
    whole = kf.DeconvolvedEDMDc(kf.Polynomial(3), noise).fit(Xn, U)
    assert pickle.loads(pickle.dumps(whole)).block_pairs_.sum() == len(X) - 1
    whole = whole.koopman_operator_
    a = kf.DeconvolvedAccumulator(template, 2, 1).add(Xn[:2001], U[:2001])
    b = kf.DeconvolvedAccumulator(template, 2, 1).add(Xn[2000:], U[2000:])
    b = pickle.loads(pickle.dumps(b))  # as if accumulated in another process
    m = a.merge(b).to_model(Xn, U)
    assert m.n_pairs_ == len(X) - 1
    np.testing.assert_allclose(m.koopman_operator_, whole, rtol=1e-9, atol=1e-11)
    other = kf.DeconvolvedAccumulator(kf.DeconvolvedEDMDc(kf.Polynomial(2), noise), 2, 1)
    with pytest.raises(kf.KoopfastError):
        a.merge(other)


def test_deconvolved_model_converges_to_the_clean_one_as_M_grows():
    """The deconvolved operator approaches the clean fit; the noisy one stays biased."""
    errs = {"noisy": [], "deconvolved": []}
    for M in (2_000, 20_000, 200_000):
        e = {"noisy": [], "deconvolved": []}
        for seed in range(3):
            X, U, Xn, noise = _vdp(M, 0.2, 7 + seed)
            k = kf.EDMDc(kf.Polynomial(2)).fit(X, U).koopman_operator_
            kn = kf.EDMDc(kf.Polynomial(2)).fit(Xn, U).koopman_operator_
            kd = kf.DeconvolvedEDMDc(kf.Polynomial(2), noise, n_blocks=1).fit(Xn, U)
            e["noisy"].append(np.linalg.norm(kn - k))
            e["deconvolved"].append(np.linalg.norm(kd.koopman_operator_ - k))
        for key in errs:
            errs[key].append(np.mean(e[key]))
    assert errs["deconvolved"][-1] < 0.2 * errs["deconvolved"][0]
    assert errs["deconvolved"][-1] < 0.1 * errs["noisy"][-1]


# -- against the plain-numpy transcription of method.md ------------------------------------------
_CENTERS = np.array([[0.1, -0.2, 0.3], [-0.4, 0.5, 0.0]])


@pytest.mark.parametrize(
    "dictionary,features,noise,on_inputs",
    [
        (
            kf.Polynomial(3),
            lambda: rd.polynomial_features(3, 3),
            kf.UniformNoise([0.0, -0.05], [0.1, 0.08]),
            False,
        ),
        (
            kf.Polynomial(2),
            lambda: rd.polynomial_features(3, 2),
            kf.GaussianNoise([0.01, -0.02, 0.03], [0.05, 0.04, 0.02]),
            True,
        ),
        (
            kf.Trigonometric(angles=[0, 1], multipliers=[2, 0]),
            lambda: rd.trigonometric_features(3, [0, 1], [2, 0]),
            kf.GaussianNoise([0.02, 0.0], [0.1, 0.05]),
            False,
        ),
        (
            kf.Concat(kf.Polynomial(2), kf.RadialBasis(_CENTERS, kind="gaussian", epsilon=0.8)),
            lambda: rd.concat_features(
                3, rd.polynomial_features(3, 2), rd.gaussian_rbf_features(_CENTERS, 0.8)
            ),
            kf.GaussianNoise([0.01, 0.0], [0.06, 0.04]),
            False,
        ),
        (
            kf.Polynomial(3),
            lambda: rd.polynomial_features(3, 3),
            kf.LaplaceNoise([0.01, -0.02], [0.04, 0.03]),
            False,
        ),
    ],
    ids=[
        "poly3-uniform",
        "poly2-gauss-inputs",
        "trig-gauss",
        "concat-rbf",
        "poly3-laplace",
    ],
)
def test_moments_equal_the_numpy_transcription(dictionary, features, noise, on_inputs):
    """G_dec, A_dec and K_dec of the library equal method.md written in numpy, on several
    trajectories of different lengths."""
    out = [collect_vanderpol(n, rng=s) for n, s in [(120, 1), (75, 2), (40, 3)]]
    xs, us = [x for x, _ in out], [u for _, u in out]
    rng = np.random.default_rng(0)
    n = 3 if on_inputs else 2
    dz = [noise.expand(n).sample(len(x), rng) for x in xs]
    xs = [x + d[:, :2] for x, d in zip(xs, dz, strict=True)]
    if on_inputs:
        us = [u + d[:, 2:] for u, d in zip(us, dz, strict=True)]
    m = kf.DeconvolvedEDMDc(dictionary, noise, n_blocks=1, on_inputs=on_inputs).fit(xs, us)
    e = noise.expand(n)
    if isinstance(e, kf.UniformNoise):
        spec = {"kind": "uniform", "low": e.low, "high": e.high}
    elif isinstance(e, kf.LaplaceNoise):
        spec = {"kind": "laplace", "mean": e.mean, "scale": e.scale}
    else:
        spec = {"kind": "gaussian", "mean": e.mean, "std": e.std}
    G, A, M = rd.deconvolved_gram(features(), spec, xs, us)
    K, _ = rd.deconvolved_koopman(G, A)
    assert m.n_pairs_ == M
    scale = np.abs(G).max()
    np.testing.assert_allclose(m.gram_, G, rtol=0, atol=1e-12 * scale)
    np.testing.assert_allclose(m.cross_, A, rtol=0, atol=1e-12 * np.abs(A).max())
    np.testing.assert_allclose(m.koopman_operator_, K, rtol=0, atol=1e-8 * np.abs(K).max())


# -- Laplace noise (issue 17: a noise model added through the core's one description) ------------
def test_laplace_deconvolved_gram_is_unbiased():
    """The mean over many noise draws of the deconvolved Gram approaches the clean Gram (written
    in numpy), within five standard errors per entry; the plain noisy Gram does not."""
    X, U = collect_vanderpol(300, rng=4)
    noise = kf.LaplaceNoise([0.02, -0.01], [0.08, 0.06])
    feats = rd.polynomial_features(3, 2)
    Z = np.hstack([X, U])[:-1]
    P = np.stack([rd.feature_values(f, Z) for f in feats], axis=1)
    clean = P.T @ P / len(Z)
    rng = np.random.default_rng(9)
    dec, plain = [], []
    for _ in range(300):
        Xn = kf.add_noise(X, noise, rng)
        dec.append(kf.DeconvolvedEDMDc(kf.Polynomial(2), noise, n_blocks=1).fit(Xn, U).gram_)
        Zn = np.hstack([Xn, U])[:-1]
        Pn = np.stack([rd.feature_values(f, Zn) for f in feats], axis=1)
        plain.append(Pn.T @ Pn / len(Zn))
    dec, plain = np.array(dec), np.array(plain)
    se = dec.std(axis=0, ddof=1) / np.sqrt(len(dec)) + 1e-15
    z = np.abs(dec.mean(axis=0) - clean) / se
    assert z.max() < 5.0, z.max()
    z_plain = np.abs(plain.mean(axis=0) - clean) / (
        plain.std(axis=0, ddof=1) / np.sqrt(300) + 1e-15
    )
    assert z_plain.max() > 20.0  # the noise bias is visible at this number of draws


def test_laplace_noise_works_wherever_a_noise_model_does(case):
    X, U, Xn, _, clean, noisy = case
    noise = kf.LaplaceNoise(0.0, 0.02 * np.abs(X).max(axis=0))
    for est in ("deconvolved", "first_order", "second_order"):
        s = kf.NoiseSensitivity(noisy, noise, estimator=est, n_samples=4, random_state=1)
        assert s.estimator_ == est and np.all(np.isfinite(s.delta_koopman_))
    m = kf.DeconvolvedEDMDc(kf.Polynomial(3), noise).fit(Xn, U)
    assert pickle.loads(pickle.dumps(m)).koopman_operator_.tolist() == m.koopman_operator_.tolist()
    # Gaussian RBF features need Gaussian noise: refused by the fit, as for uniform noise, and the
    # sensitivity falls back to the second-order expansion with a warning naming the law.
    rbf = kf.RadialBasis(np.zeros((2, 3)), kind="gaussian")
    with pytest.raises(kf.UnsupportedError, match="Laplace"):
        kf.DeconvolvedEDMDc(rbf, noise).fit(Xn, U)
    with pytest.raises(kf.UnsupportedError, match="uniform"):
        kf.DeconvolvedEDMDc(rbf, kf.UniformNoise(0.0, 0.01)).fit(Xn, U)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kf.RankWarning)
        fitted = kf.EDMDc(rbf).fit(Xn, U)
    with pytest.warns(kf.DeconvolutionWarning, match="Laplace"):
        s = kf.NoiseSensitivity(fitted, noise)
    assert s.estimator_ == "second_order"
