"""The trust layer of the Koopman controller (issue 15) and the layer built in the core from the
model and its correction (issue 17, "no round trips"): the trust decision against a brute-force
reference (every band member's refinement solved in full, the support from numpy), exact
fallbacks to ``u_o`` in constructed untrustworthy cases, and the trust layer equal to the plain
layer where the band is zero."""

from __future__ import annotations

import warnings

import koopfast as kf
import numpy as np
import pytest
from koopfast import _core
from koopfast.robot import KoopmanController, NominalController, semicircle, track
from koopfast.systems.rosbot import Rosbot, RosbotParams, collect_rosbot

UNICYCLE = kf.Trigonometric(angles=[2], multipliers=[3, 4])
BOUNDS = np.array([[-1.0, 1.0], [-3.0, 3.0]])
W, RHO = np.array([1.0, 1.0, 0.0]), np.array([0.002, 0.002])


@pytest.fixture(scope="module")
def data():
    return collect_rosbot(6, 300, rng=5, params=RosbotParams(), pose0=np.zeros(3))


@pytest.fixture(scope="module")
def noisy_case(data):
    X, U = data
    noise = kf.paper_uniform(0.5, [1.0, 2.0, 0.0])
    noisy = kf.EDMDc(UNICYCLE).fit(kf.add_noise(X, noise, rng=2), U)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sens = kf.NoiseSensitivity(noisy, noise)
    return noisy, sens


def _points(model, sens, n=40):
    """States, nominal inputs and targets along a Kanayama run on the semicircle."""
    ref = semicircle()
    run = track(Rosbot(RosbotParams(), rng=1), NominalController(), ref, pose0=[0.05, -0.05, 0.1])
    ctrl = KoopmanController(model, sens)
    idx = np.linspace(0, len(run.commands) - 1, n).astype(int)
    return [(run.poses[k], run.nominal[k], ctrl.target(k, run.poses[k], ref)) for k in idx]


def _refiner(model, f, iters=200):
    return _core.KoopmanRefiner(
        model.dictionary_, np.ascontiguousarray(f), model.nx_, W, RHO, BOUNDS, 3, iters
    )


#: chi2_2(0.95) = -2 ln(0.05): the radius of the trust layer's test for two inputs.
CRIT = -2.0 * np.log(0.05)


def _brute_force(model, sens, data, x, u_o, target):
    """The trust decision from its definition, with every jackknife member's refinement solved
    in full (not one Newton step) on the leave-one-block-out fit itself, and the support from
    numpy features of the training data. Returns (status, reason, u, u*, std, chi2)."""
    nx = model.nx_
    sel = model.selection_
    f = model.koopman_operator_[:, sel[:nx]] - sens.delta_koopman_[:, sel[:nx]]
    u_star = _refiner(model, f).refine(x, u_o, target)
    # support: every z_k of the corrected rollout, k = 0 .. H, within the features' range
    feats = np.vstack([model.transform(a, b) for a, b in zip(*data, strict=True)])
    lo, hi = feats.min(axis=0), feats.max(axis=0)
    s = x.copy()
    inside = True
    for _ in range(3 + 1):
        psi = model.transform(s, u_star)
        inside &= bool(np.all((lo <= psi) & (psi <= hi)))
        s = psi @ f
    if not inside:
        return "fallback", "support", u_o, u_star, None, None
    jk = sens.deconvolution_.jackknife
    n = len(jk)
    delta = np.array([_refiner(model, k[:, sel[:nx]]).refine(x, u_o, target) - u_star for k in jk])
    # jackknife variance + squared jackknife bias of u*
    mean = delta.mean(axis=0)
    var = (n - 1) / n * (delta - mean).T @ (delta - mean)
    bias = (n - 1) * mean
    mse = var + np.outer(bias, bias)
    d = u_star - u_o
    chi2 = float(d @ np.linalg.solve(mse, d))
    std = np.sqrt(np.diag(mse))
    keep = max(0.0, 1.0 - np.sqrt(CRIT / chi2))
    if keep == 0:
        return "fallback", "band", u_o, u_star, std, chi2
    return "shrunk", "band", u_o + keep * d, u_star, std, chi2


def _case(data, c):
    X, U = data
    noise = kf.paper_uniform(c, [1.0, 2.0, 0.0])
    noisy = kf.EDMDc(UNICYCLE).fit(kf.add_noise(X, noise, rng=2), U)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return noisy, kf.NoiseSensitivity(noisy, noise)


def test_trust_decision_matches_a_brute_force_reference(data, noisy_case):
    # c = 0.1: some refinements beyond their error's radius (shrunk); c = 0.5: none (fallback)
    statuses = set()
    compared = 0
    for noisy, sens in (_case(data, 0.1), noisy_case):
        assert sens.band_ == "jackknife" and sens.n_dropped_ == 0
        ctrl = KoopmanController(noisy, sens, weights=W, rho=RHO, bounds=BOUNDS)
        assert ctrl.layer.n_members == len(sens.ensemble_) and ctrl.layer.model_fallback is None
        compared += _compare(ctrl, noisy, sens, data, statuses)
    assert compared >= 20
    assert "shrunk" in statuses and "fallback" in statuses


def _compare(ctrl, noisy, sens, data, statuses) -> int:
    compared = 0
    for x, u_o, t in _points(noisy, sens):
        got = ctrl.layer_step(x, u_o, t)
        status, reason, u_bf, u_star, std, chi2 = _brute_force(noisy, sens, data, x, u_o, t)
        np.testing.assert_allclose(got.refined, u_star, atol=1e-8)
        statuses.add(got.status)
        if std is None:
            assert (got.status, got.reason) == (status, reason)
            np.testing.assert_array_equal(got.u, u_o)
            continue
        # One Newton step per member against the full solve: equal to first order in the
        # members' deviation (up to 10.5 % here, with the core's noise stream; a wrong scaling
        # of the jackknife spread would be off by sqrt(J - 1) = 4.4, a missing bias term by
        # more where it matters).
        np.testing.assert_allclose(got.std, std, rtol=0.15, atol=1e-6)
        d = u_star - u_o
        if got.status == "fallback":
            np.testing.assert_array_equal(got.u, u_o)
        else:
            # the applied input lies on the segment from u_o to u*
            keep = float((got.u - u_o) @ d / (d @ d))
            np.testing.assert_allclose(got.u, u_o + keep * d, atol=1e-12)
            assert 0 < keep <= 1
        # Away from the radius (chi2 off by up to the std's 15 % squared), the same decision,
        # and the share kept within what that uncertainty of chi2 allows.
        if chi2 > 1.35 * CRIT or chi2 < CRIT / 1.35:
            assert (got.status, got.reason) == (status, reason), (got, status, chi2)
            if status == "shrunk":
                lo_keep = 1 - np.sqrt(1.35 * CRIT / chi2)
                hi_keep = 1 - np.sqrt(CRIT / (1.35 * chi2))
                assert max(lo_keep, 0) - 1e-12 <= keep <= hi_keep + 1e-12, (keep, chi2)
            compared += 1
        assert got.converged and got.iterations < 20
    return compared


def test_the_trust_level_sets_the_radius(data):
    # Same model, members and chi2 at every step; only the radius differs: where both layers
    # shrink, 1 - keep scales with sqrt(chi2_2(level)) = sqrt(-2 ln(1 - level)) exactly, and a
    # step one level shrinks the other does at least as strongly.
    noisy, sens = _case(data, 0.1)
    kw = {"weights": W, "rho": RHO, "bounds": BOUNDS}
    layers = {lv: KoopmanController(noisy, sens, trust_level=lv, **kw) for lv in (0.5, 0.95, 0.99)}
    radius = {lv: np.sqrt(-2.0 * np.log(1.0 - lv)) for lv in layers}
    both = 0
    for x, u_o, t in _points(noisy, sens):
        steps = {lv: c.layer_step(x, u_o, t) for lv, c in layers.items()}
        s95 = steps[0.95]
        d = s95.refined - u_o
        keep = {}
        for lv, s in steps.items():
            np.testing.assert_array_equal(s.refined, s95.refined)
            np.testing.assert_array_equal(s.std, s95.std)
            keep[lv] = 0.0 if s.status == "fallback" else float((s.u - u_o) @ d / (d @ d))
        assert keep[0.5] >= keep[0.95] >= keep[0.99]
        for lo, hi in ((0.5, 0.95), (0.95, 0.99)):
            if 0 < keep[lo] < 1 and 0 < keep[hi] < 1 and s95.reason == "band":
                np.testing.assert_allclose(
                    (1 - keep[hi]) / (1 - keep[lo]), radius[hi] / radius[lo], rtol=1e-12
                )
                both += 1
    assert both >= 5
    for bad in (0.0, 1.0, -0.2, 1.5, float("nan")):
        with pytest.raises(ValueError, match="trust_level must be a confidence level in"):
            KoopmanController(noisy, sens, trust_level=bad)


def test_support_and_numerical_fallbacks_apply_u_o_exactly(noisy_case):
    noisy, sens = noisy_case
    ctrl = KoopmanController(noisy, sens)
    u_o = np.array([0.31, 0.27])
    far = ctrl.layer_step(np.array([40.0, -30.0, 0.2]), u_o, np.array([40.0, -30.0, 0.2]))
    assert (far.status, far.reason) == ("fallback", "support")
    np.testing.assert_array_equal(far.u, u_o)
    # backwards: the training data never drove with v < 0
    back = ctrl.layer_step(np.zeros(3), np.array([-0.5, 0.0]), np.array([-0.2, 0.0, 0.0]))
    assert (back.status, back.reason) == ("fallback", "support")
    np.testing.assert_array_equal(back.u, [-0.5, 0.0])
    # a rollout that overflows
    huge = ctrl.layer_step(np.array([1e300, 1e300, 0.0]), u_o, np.zeros(3))
    assert (huge.status, huge.reason) == ("fallback", "numerical")
    np.testing.assert_array_equal(huge.u, u_o)


def test_model_fallback_where_the_deconvolved_gram_lost_directions(data):
    X, U = data
    noise = kf.UniformNoise([0.0, 0.0, 0.0], [1e6, 1e6, 0.0])
    noisy = kf.EDMDc(UNICYCLE).fit(X, U)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sens = kf.NoiseSensitivity(noisy, noise)
    assert sens.n_dropped_ > 0
    ctrl = KoopmanController(noisy, sens)
    assert "G_dec" in ctrl.layer.model_fallback
    ref = semicircle()
    run = track(Rosbot(RosbotParams(), rng=0), ctrl, ref)
    kan = track(Rosbot(RosbotParams(), rng=0), NominalController(), ref)
    assert set(run.status) == {"fallback"} and set(run.reason) == {"model"}
    np.testing.assert_array_equal(run.commands, kan.commands)
    np.testing.assert_array_equal(run.poses, kan.poses)


def _linear_data(rng):
    """Trajectories of an exactly linear system, so that EDMDc with a degree-1 dictionary is
    exact and every jackknife refit equals the fit: the band is zero (to rounding)."""
    rng = np.random.default_rng(rng)
    a = np.array([[1.0, 0.1, 0.0], [0.0, 0.95, 0.1], [0.02, 0.0, 0.9]])
    b = np.array([[0.0, 0.05], [0.1, 0.0], [0.0, 0.1]])
    X, U = [], []
    for _ in range(4):
        u = rng.uniform(-1, 1, (400, 2))
        x = np.zeros((400, 3))
        x[0] = rng.uniform(-1, 1, 3)
        for k in range(399):
            x[k + 1] = a @ x[k] + b @ u[k]
        X.append(x)
        U.append(u)
    return X, U


def test_trust_equals_plain_where_the_band_is_zero():
    X, U = _linear_data(0)
    model = kf.EDMDc(kf.Polynomial(degree=1)).fit(X, U)
    sens = kf.NoiseSensitivity(model, kf.GaussianNoise([0.0] * 3, [0.0] * 3))
    assert np.abs(sens.delta_koopman_).max() < 1e-7
    kw = {"weights": (1.0, 1.0, 1.0), "rho": (0.01, 0.01), "bounds": ((-1, 1), (-1, 1))}
    trust = KoopmanController(model, sens, **kw)
    plain = KoopmanController(model, sens, trust=None, **kw)
    bare = KoopmanController(model, **kw)
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = rng.uniform(-0.3, 0.3, 3)
        u_o = rng.uniform(-0.3, 0.3, 2)
        t = x + rng.uniform(-0.05, 0.05, 3)
        a, b, c = (
            trust.layer_step(x, u_o, t),
            plain.layer_step(x, u_o, t),
            bare.layer_step(x, u_o, t),
        )
        assert b.status == "trusted" and b.reason is None
        # "Zero" is the rounding of the deconvolved moments (dK ~ 1e-9 here): against a band of
        # that size every refinement but one of the same size is significant.
        assert np.all(a.std < 1e-7)
        if np.abs(b.u - u_o).max() > 1e-6:
            assert a.status in ("trusted", "shrunk") and a.reason in (None, "band")
        np.testing.assert_allclose(a.u, b.u, atol=1e-6)
        np.testing.assert_allclose(b.u, c.u, atol=1e-6)


def test_the_layer_is_built_in_the_core_from_the_model_and_its_correction(noisy_case):
    noisy, sens = noisy_case
    ctrl = KoopmanController(noisy, sens, trust=None)
    clean_est = KoopmanController(sens.corrected_model())
    x, u = np.array([0.2, 0.4, 0.3]), np.array([0.3, 0.2])
    np.testing.assert_allclose(ctrl.layer.rollout(x, u), clean_est.layer.rollout(x, u), atol=1e-12)
    sel = noisy.selection_[:3]
    f = noisy.koopman_operator_[:, sel] - sens.delta_koopman_[:, sel]
    np.testing.assert_allclose(
        ctrl.layer.rollout(x, u), _refiner(noisy, f).rollout(x, u), rtol=1e-13, atol=1e-13
    )


# -- issue 17's defects of the controller and the references ------------------------------------
def test_controller_arguments_give_clear_errors(data, noisy_case):
    noisy, sens = noisy_case
    with pytest.raises(kf.KoopfastError, match="iters must be an integer >= 1, got -1"):
        KoopmanController(noisy, iters=-1)
    with pytest.raises(kf.KoopfastError, match="horizon must be an integer >= 1, got 0"):
        KoopmanController(noisy, horizon=0)
    for hold in (0, -0.1, float("nan"), float("inf")):
        with pytest.raises(kf.KoopfastError, match="hold must be a positive number"):
            KoopmanController(noisy, hold=hold)
    with pytest.raises(kf.KoopfastError, match="trust must be 'band' or None"):
        KoopmanController(noisy, sens, trust="always")
    other = kf.EDMDc(UNICYCLE).fit(*collect_rosbot(3, 200, rng=9, params=RosbotParams()))
    with pytest.raises(kf.KoopfastError, match="computed for another model"):
        KoopmanController(other, sens)
    with pytest.raises(kf.KoopfastError, match="needs the correction's band"):
        KoopmanController(noisy, kf.NoiseSensitivity(noisy, sens.noise, n_blocks=1))
    ctrl = KoopmanController(noisy, sens)
    ref = semicircle()
    with pytest.raises(kf.KoopfastError, match="step k must be in 0..100"):
        ctrl.step(-5, ref.start_pose, ref)
    with pytest.raises(kf.KoopfastError, match="step k must be in"):
        NominalController().step(len(ref), ref.start_pose, ref)


def test_references_refuse_unbounded_sizes():
    with pytest.raises(_core.ResourceLimitError, match=r"50,000,001 samples \(period / 2 / dt"):
        semicircle(1e7)
    with pytest.raises(_core.ResourceLimitError, match="duration / dt"):
        track(
            Rosbot(RosbotParams()),
            NominalController(),
            lambda t: np.column_stack([t, 0 * t]),
            duration=1e9,
        )
    with pytest.raises(_core.ResourceLimitError, match="samples"):
        kf.robot.figure_eight(1e9)
