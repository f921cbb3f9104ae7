"""Noise sensitivity of K, its spectrum and its predictions, against finite differences of refits,
numpy eigendecompositions, method.md's formulas in numpy and Monte Carlo refits."""

from __future__ import annotations

import warnings

import koopfast as kf
import numpy as np
import pytest
import reference as ref
from koopfast.systems import VanderPol, collect_vanderpol

rel = ref.relative_error
_EST = {1: "first_order", 2: "second_order"}


def _noise(xs):
    return kf.paper_uniform(0.2, np.abs(xs[0][0]))


@pytest.fixture
def setup(sens_case, vdp_trajs):
    """(name, model, numpy features, xs, us, NoiseSensitivity(estimator="second_order"))."""
    name, d, f = sens_case
    xs, us = vdp_trajs
    m = kf.EDMDc(d).fit(xs, us)
    s = kf.NoiseSensitivity(m, _noise(xs), estimator="second_order", n_samples=16, random_state=0)
    return name, m, f, xs, us, s


def _small_dX(xs, seed=0):
    rng = np.random.default_rng(seed)
    return [0.01 * rng.standard_normal(x.shape) for x in xs]


# -- dK ------------------------------------------------------------------------------------------
def test_delta_koopman_vs_refits(setup):
    name, m, f, xs, us, _ = setup
    dX = _small_dX(xs)
    dK = kf.delta_koopman(m, dX)
    assert dK.shape == m.koopman_operator_.shape
    fd = ref.central_difference(
        lambda e: ref.fit(f, [x + e * d for x, d in zip(xs, dX, strict=True)], us), 1e-3
    )
    assert rel(dK, fd) < 1e-5, name


def test_delta_koopman_single_trajectory_array(vdp_one):
    X, U = vdp_one
    f = lambda Z: ref.polynomial(Z, 3)  # noqa: E731
    m = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
    dX = 0.01 * np.random.default_rng(1).standard_normal(X.shape)
    dK = kf.delta_koopman(m, dX)
    np.testing.assert_array_equal(dK, kf.delta_koopman(m, [dX]))
    fd = ref.central_difference(lambda e: ref.fit(f, [X + e * dX], [U]), 1e-3)
    assert rel(dK, fd) < 1e-5
    # linear in dX
    assert rel(kf.delta_koopman(m, 3.0 * dX), 3.0 * dK) < 1e-12


def test_delta_koopman_tikhonov(vdp_trajs):
    xs, us = vdp_trajs
    f = lambda Z: ref.polynomial(Z, 2)  # noqa: E731
    m = kf.EDMDc(kf.Polynomial(2), alpha=1e-3).fit(xs, us)
    dX = _small_dX(xs, 2)
    fd = ref.central_difference(
        lambda e: ref.fit(f, [x + e * d for x, d in zip(xs, dX, strict=True)], us, alpha=1e-3), 1e-3
    )
    assert rel(kf.delta_koopman(m, dX), fd) < 1e-5


@pytest.mark.parametrize("noise_kind", ["paper", "gaussian", "scalar"])
def test_order1_equals_delta_koopman_of_the_mean(noise_kind, vdp_trajs):
    xs, us = vdp_trajs
    m = kf.EDMDc(kf.Polynomial(3)).fit(xs, us)
    noise = {
        "paper": _noise(xs),
        "gaussian": kf.GaussianNoise([0.02, -0.01], [0.05, 0.03]),
        "scalar": kf.UniformNoise(0.0, 0.04),
    }[noise_kind]
    mu = noise.expand(2).mean
    s = kf.NoiseSensitivity(m, noise, estimator="first_order", n_samples=0)
    dK = kf.delta_koopman(m, [np.broadcast_to(mu, x.shape) for x in xs])
    assert rel(s.delta_koopman_, dK) < 1e-12


def _derivatives(f):
    """(jacobian, hessian) of a reference feature map: analytic for polynomials, else FD."""
    return (lambda Z: ref.fd_jacobian(f, Z, 1e-6)), (lambda Z: ref.fd_hessian(f, Z, 1e-4))


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("noise_kind", ["paper", "gaussian", "sampled"])
def test_noise_mean_matches_method_md_formula(order, noise_kind, vdp_trajs):
    """``E[dK]`` equals method.md's formula written in numpy (mean, covariance, Hessian terms)."""
    xs, us = vdp_trajs
    m = kf.EDMDc(kf.Polynomial(3)).fit(xs, us)
    rng = np.random.default_rng(4)
    noise = {
        "paper": _noise(xs),
        "gaussian": kf.GaussianNoise([0.02, -0.01], [0.05, 0.03]),
        # correlated between the two states
        "sampled": kf.SampledNoise(
            rng.normal(size=(50, 2)) @ np.array([[0.03, 0.01], [0.0, 0.02]]) + [0.01, 0.0]
        ),
    }[noise_kind]
    s = kf.NoiseSensitivity(m, noise, estimator=_EST[order], n_samples=0)
    expected = ref.noise_mean_delta_koopman(
        lambda Z: ref.polynomial(Z, 3),
        lambda Z: ref.polynomial_jacobian(Z, 3),
        lambda Z: ref.polynomial_hessian(Z, 3),
        xs,
        us,
        noise.mean,
        noise.covariance,
        order,
    )
    # the pinv derivative carries cond(G)^2 ~ 2e8 times the rounding of G
    assert rel(s.delta_koopman_, expected) < 1e-6


def test_noise_mean_formula_other_dictionaries(setup):
    name, m, f, xs, us, s = setup
    noise = _noise(xs)
    jac, hess = _derivatives(f)
    expected = ref.noise_mean_delta_koopman(f, jac, hess, xs, us, noise.mean, noise.covariance, 2)
    assert rel(s.delta_koopman_, expected) < 1e-5, name


def test_corrected_model(setup):
    _, m, _, _, _, s = setup
    c = s.corrected_model()
    np.testing.assert_array_equal(c.koopman_operator_, m.koopman_operator_ - s.delta_koopman_)
    x, u = np.array([[0.2, -0.1]]), np.array([[0.3]])
    np.testing.assert_allclose(
        c.predict(x, u), m.predict(x, u) - s.prediction_error(x, u), rtol=1e-12, atol=1e-14
    )


# -- spectrum ------------------------------------------------------------------------------------
def test_delta_eigenvalues_vs_fd(setup):
    name, m, _, _, _, s = setup
    K, dK = m.koopman_operator_, s.delta_koopman_
    fd = ref.central_difference(lambda e: ref.spectrum(K + e * dK)[0], 1e-6)
    assert rel(s.delta_eigenvalues_, fd) < 1e-5, name


def test_delta_eigenvectors_satisfy_the_perturbed_eigen_equations(setup):
    """``dK xi + K dxi = dlambda xi + lambda dxi`` and ``w* dK + dw* K = dlambda w* + lambda dw*``
    hold whatever normalization the library chose."""
    _, m, _, _, _, s = setup
    K, dK = m.koopman_operator_, s.delta_koopman_
    lam, xi, w = m.eigenvalues_, m.eigenvectors_, m.left_eigenvectors_
    dlam, dxi, dw = s.delta_eigenvalues_, s.delta_eigenvectors_, s.delta_left_eigenvectors_
    r = dK @ xi + K @ dxi - xi * dlam - dxi * lam
    assert np.linalg.norm(r) < 1e-9 * np.linalg.norm(dK) * np.linalg.norm(xi)
    rw = w @ dK + dw @ K - dlam[:, None] * w - lam[:, None] * dw
    assert np.linalg.norm(rw) < 1e-9 * np.linalg.norm(dK) * np.linalg.norm(w)


def test_spectral_margin(setup):
    _, m, _, _, _, s = setup
    sm = s.spectral_margin()
    lam, d = m.eigenvalues_, s.delta_eigenvalues_
    np.testing.assert_allclose(sm["fitted"], np.abs(lam))
    np.testing.assert_allclose(sm["clean_estimate"], np.abs(lam - d))
    np.testing.assert_array_equal(
        sm["crosses_unit_circle"], (np.abs(lam) > 1) != (np.abs(lam - d) > 1)
    )


# -- prediction errors ---------------------------------------------------------------------------
def test_modal_all_modes_equals_direct(setup, test_points):
    name, m, _, _, _, s = setup
    x, u = test_points
    direct = s.prediction_error(x, u)
    modal = s.prediction_error(x, u, method="modal")
    assert rel(modal, direct) < 1e-9, name
    assert rel(s.error_matrix("modal"), s.error_matrix("direct")) < 1e-9
    np.testing.assert_allclose(s.error_matrix(), s.delta_koopman_[:, m.selection_], rtol=0, atol=0)
    assert direct.shape == (len(x), 2)
    assert s.prediction_error(x[0], u[0]).shape == (2,)
    np.testing.assert_allclose(
        direct,
        m.transform(x, u) @ s.delta_koopman_[:, [1, 2]],
        rtol=1e-12,
        atol=1e-12 * np.abs(direct).max(),
    )


@pytest.mark.parametrize("n_modes", [1, 2, 3, 4, 6])
def test_truncated_modal_is_the_derivative_of_the_truncated_prediction(n_modes, setup, test_points):
    name, m, _, _, _, s = setup
    K, dK = m.koopman_operator_, s.delta_koopman_
    kept = ref.kept_modes(ref.spectrum(K)[0], n_modes)
    B = m.B_
    fd = ref.central_difference(lambda e: ref.modal_operator(K + e * dK, kept) @ B, 1e-6)
    assert np.abs(fd.imag).max() < 1e-8 * np.abs(fd).max()
    D = s.error_matrix("modal", n_modes=n_modes)
    assert D.shape == B.shape
    assert rel(D, fd.real) < 1e-5, (name, n_modes, kept)
    x, u = test_points
    # The same products summed in another order: rounding bounded by the sum of |terms|.
    psi = m.transform(x, u)
    bound = 1e-13 * (np.abs(psi) @ np.abs(D[:, :2])) + 1e-15
    diff = np.abs(s.prediction_error(x, u, method="modal", n_modes=n_modes) - psi @ D[:, :2])
    assert np.all(diff <= bound), (diff / bound).max()


@pytest.mark.parametrize(
    "method,horizon",
    [
        ("modal", 1),
        ("modal", 3),
        ("modal", 10),
        ("direct", 1),
        ("direct", 3),
        ("direct", 10),
    ],
)
def test_horizon_error_vs_fd_of_powers(method, horizon, setup, test_points):
    name, m, _, _, _, s = setup
    K, dK, B = m.koopman_operator_, s.delta_koopman_, m.B_
    fd = ref.central_difference(lambda e: np.linalg.matrix_power(K + e * dK, horizon) @ B, 1e-6)
    D = s.error_matrix(method, horizon=horizon)
    assert rel(D, fd) < 1e-6, (name, method, horizon)
    x, u = test_points
    np.testing.assert_allclose(
        s.prediction_error(x, u, method=method, horizon=horizon),
        m.transform(x, u) @ fd[:, :2],
        rtol=1e-5,
        atol=1e-8 * np.abs(fd).max(),
    )


# -- second order vs Monte Carlo -----------------------------------------------------------------
@pytest.fixture(scope="module")
def mc_problem():
    X, U = collect_vanderpol(1000, rng=21)
    return X, U, kf.EDMDc(kf.Polynomial(2)).fit(X, U)


def _mc_mean(model, X, U, mu, draws):
    """Antithetic Monte Carlo of ``E[K(X + n)] - K(X)`` with ``n = mu +- e`` (symmetric noise):
    returns the mean and its standard error (Q, Q)."""
    fit = kf.EDMDc(model.dictionary)
    K0 = model.koopman_operator_
    d = np.array(
        [
            0.5
            * (fit.fit(X + mu + e, U).koopman_operator_ + fit.fit(X + mu - e, U).koopman_operator_)
            - K0
            for e in draws
        ]
    )
    return d.mean(0), d.std(0) / np.sqrt(len(d))


def test_second_order_mean_vs_monte_carlo_zero_mean(mc_problem):
    """Zero-mean noise: order 1 gives 0, order 2 gives the errors-in-variables bias that refits
    show, up to O(sigma^4) and O(1/M) terms (so halving sigma shrinks the relative gap)."""
    X, U, m = mc_problem
    z = np.random.default_rng(8).standard_normal((300,) + X.shape)  # common random numbers
    gaps = {}
    for sd in (0.02, 0.01):
        noise = kf.GaussianNoise(0.0, sd)
        mc, se = _mc_mean(m, X, U, 0.0, sd * z)
        s1 = kf.NoiseSensitivity(m, noise, estimator="first_order", n_samples=0).delta_koopman_
        s2 = kf.NoiseSensitivity(m, noise, estimator="second_order", n_samples=0).delta_koopman_
        assert np.abs(s1).max() == 0.0
        assert np.linalg.norm(se) < 0.02 * np.linalg.norm(mc)  # the MC mean is well resolved
        gaps[sd] = rel(s2, mc)
        print(
            f"sd={sd}: |MC mean|={np.linalg.norm(mc):.4g} |MC se|={np.linalg.norm(se):.3g} "
            f"rel gap order2={gaps[sd]:.4f}"
        )
    assert gaps[0.01] < 0.06
    assert gaps[0.02] > 2.0 * gaps[0.01]


def test_second_order_mean_vs_monte_carlo_paper_noise(mc_problem):
    """The paper's nonnegative uniform noise: order 2 is markedly closer to the refit mean than
    order 1 (the paper's practical mean-only form)."""
    X, U, m = mc_problem
    noise = kf.paper_uniform(0.1, np.abs(X[0]))
    rng = np.random.default_rng(9)
    draws = noise.sample((300, len(X)), rng) - noise.mean
    mc, se = _mc_mean(m, X, U, noise.mean, draws)
    s1 = kf.NoiseSensitivity(m, noise, estimator="first_order", n_samples=0).delta_koopman_
    s2 = kf.NoiseSensitivity(m, noise, estimator="second_order", n_samples=0).delta_koopman_
    g1, g2 = rel(s1, mc), rel(s2, mc)
    print(
        f"|MC mean|={np.linalg.norm(mc):.4g} |MC se|={np.linalg.norm(se):.3g} "
        f"rel gap order1={g1:.4f} order2={g2:.4f}"
    )
    assert np.linalg.norm(se) < 0.05 * np.linalg.norm(mc)
    assert g2 < 0.25 * g1


# -- ensemble spread -----------------------------------------------------------------------------
def test_prediction_std_vs_linear_propagation():
    """Ensemble std of the one-step error ~ sqrt(sum_{m,i} (d err / d x_mi)^2 Var_i), with the
    derivatives from delta_koopman on unit perturbations (tiny problem, exact linearity)."""
    X, U = collect_vanderpol(30, rng=3)
    m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    noise = kf.paper_uniform(0.2, np.abs(X[0]))
    var = np.diag(noise.covariance)
    S = 4000
    s = kf.NoiseSensitivity(m, noise, estimator="second_order", n_samples=S, random_state=1)
    assert s.ensemble_.shape == (S, m.n_features_, 3)
    x, u = np.array([[0.3, -0.2], [-0.5, 0.4], [0.1, 0.8]]), np.array([[0.2], [-0.6], [0.0]])
    psi = m.transform(x, u)
    h = 1e-3  # any scale: delta_koopman is linear; small keeps G + dG at full rank
    acc = np.zeros((len(x), 2))
    for t in range(len(X)):
        for i in range(2):
            dX = np.zeros_like(X)
            dX[t, i] = h
            g = psi @ (kf.delta_koopman(m, dX) / h)[:, [1, 2]]
            acc += g**2 * var[i]
    analytic = np.sqrt(acc)
    std = s.prediction_std(x, u)
    assert std.shape == (3, 2)
    np.testing.assert_allclose(std, analytic, rtol=0.06)
    assert s.prediction_std(x[0], u[0]).shape == (2,)
    # zero-mean draws: the ensemble mean is 0 within its standard error
    e = np.einsum("nq,sqk->snk", psi, s.ensemble_[:, :, :2])
    assert np.all(np.abs(e.mean(0)) < 5 * analytic / np.sqrt(S))
    # the std is the RMS of Psi dK_s B over the members
    np.testing.assert_allclose(std, np.sqrt(np.mean(e**2, axis=0)), rtol=1e-12)


def test_ensemble_seeding(vdp_trajs):
    xs, us = vdp_trajs
    m = kf.EDMDc(kf.Polynomial(2)).fit(xs, us)
    noise = _noise(xs)
    a = kf.NoiseSensitivity(
        m, noise, estimator="first_order", n_samples=8, random_state=5
    ).ensemble_
    b = kf.NoiseSensitivity(
        m, noise, estimator="second_order", n_samples=8, random_state=5
    ).ensemble_
    c = kf.NoiseSensitivity(
        m, noise, estimator="first_order", n_samples=8, random_state=6
    ).ensemble_
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)
    s0 = kf.NoiseSensitivity(m, noise, estimator="second_order", n_samples=0)
    assert s0.ensemble_.shape[0] == 0
    np.testing.assert_array_equal(s0.prediction_std(np.zeros((2, 2)), np.zeros((2, 1))), 0.0)


# -- the Van der Pol study, reduced --------------------------------------------------------------
TABLE_ORDER2 = {(0.1, 2000): 0.25, (0.1, 20000): 0.08, (0.2, 2000): 0.29, (0.2, 20000): 0.11}


def _vdp_errors(M, c, seed):
    """(MSE(estimated - true), MSE(true)) of the one-step x2 error over 50 test steps, for
    order 1 and order 2 (method.md's Van der Pol setting)."""
    rng = np.random.default_rng(seed)
    X, U = collect_vanderpol(M, rng)
    noise = kf.paper_uniform(c, np.abs(X[0]))
    Xn = kf.add_noise(X, noise, rng)
    clean = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
    noisy = kf.EDMDc(kf.Polynomial(3)).fit(Xn, U)
    Ut = rng.uniform(-1.0, 1.0, (50, 1))
    Xt = VanderPol().simulate(rng.uniform(-1.0, 1.0, 2), Ut)[:-1]
    true = noisy.predict(Xt, Ut)[:, 1] - clean.predict(Xt, Ut)[:, 1]
    out = {}
    for order in (1, 2):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", kf.RankChangeWarning)
            sens = kf.NoiseSensitivity(noisy, noise, estimator=_EST[order], n_samples=0)
            est = sens.prediction_error(Xt, Ut)
        out[order] = (np.mean((est[:, 1] - true) ** 2), np.mean(true**2))
    return out


N_SEEDS = 20
# The per-trial ratio MSE(est - true) / MSE(true) is heavy-tailed: a trial whose noisy model
# happens to lie close to the clean one has a tiny MSE(true), and one such trial dominates a mean
# over 20 seeds (with the core's noise stream of issue 17, seed 1 at c = 0.2, M = 20000 gives
# 14.4, and numpy's uniform draws on the same test states give 13.9). So the test pools the
# trials: the ratio of the summed MSEs over the 20 x 50 test steps.


def test_vanderpol_reduced_grid():
    rows, failures = [], []
    for c in (0.1, 0.2):
        for M in (2000, 20000):
            r = [_vdp_errors(M, c, seed) for seed in range(N_SEEDS)]
            pooled = {o: sum(x[o][0] for x in r) / sum(x[o][1] for x in r) for o in (1, 2)}
            r1, r2 = pooled[1], pooled[2]
            rows.append((c, M, r1, r2, float(np.median([x[2][0] / x[2][1] for x in r]))))
            if r2 > 1.25 * TABLE_ORDER2[(c, M)] + 0.02:
                failures.append(
                    f"order 2, c={c}, M={M}: {r2:.3f} > 1.25 x {TABLE_ORDER2[(c, M)]} + 0.02"
                )
            if not 0.4 <= r1 <= 1.6:
                failures.append(f"order 1, c={c}, M={M}: {r1:.3f} not in [0.4, 1.6]")
            if not r2 < r1:
                failures.append(f"c={c}, M={M}: order 2 ({r2:.3f}) not better than order 1")
    print("\n   c       M   order1   order2 (pooled)   (table order2)   order2 median ratio")
    for c, M, r1, r2, med in rows:
        print(f"{c:4.1f} {M:7d} {r1:8.3f} {r2:8.3f}   ({TABLE_ORDER2[(c, M)]:.2f})   {med:.3f}")
    assert not failures, "; ".join(failures)
