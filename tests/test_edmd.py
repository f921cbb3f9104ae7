"""EDMDc fit, spectrum, predictions, pickling, chunked fitting, user dictionaries and the GIL,
against the plain-numpy reference of method.md."""

from __future__ import annotations

import pickle
import threading
import time
import warnings

import koopfast as kf
import numpy as np
import pytest
import reference as ref


def _rel(a, b):
    return ref.relative_error(a, b)


# -- fit -----------------------------------------------------------------------------------------
def test_fit_matches_reference(case, vdp_trajs):
    name, d, f = case
    xs, us = vdp_trajs
    m = kf.EDMDc(d).fit(xs, us)
    G, A, M = ref.gram_cross(f, xs, us)
    assert m.n_pairs_ == M == sum(len(x) - 1 for x in xs)
    assert (m.nx_, m.nu_, m.n_features_) == (2, 1, G.shape[0])
    assert _rel(m.gram_, G) < 1e-13
    assert _rel(m.cross_, A) < 1e-13
    assert m.rank_ == G.shape[0]
    np.testing.assert_allclose(
        m.singular_values_,
        np.linalg.svd(G, compute_uv=False),
        rtol=1e-9,
        atol=1e-14 * np.abs(G).max(),
    )
    # K inherits the conditioning of G: allow a few ulps times cond(G)
    assert _rel(m.koopman_operator_, ref.koopman(G, A)) < 1e-15 * np.linalg.cond(G) + 1e-12, name
    np.testing.assert_array_equal(m.selection_, [1, 2, 3])


def test_pairs_never_cross_trajectories(vdp_trajs):
    """Fitting the concatenation as one trajectory adds the two boundary pairs; the list fit
    does not."""
    xs, us = vdp_trajs
    f = lambda Z: ref.polynomial(Z, 2)  # noqa: E731
    m_list = kf.EDMDc(kf.Polynomial(2)).fit(xs, us)
    m_cat = kf.EDMDc(kf.Polynomial(2)).fit(np.vstack(xs), np.vstack(us))
    assert m_cat.n_pairs_ == m_list.n_pairs_ + 2
    assert _rel(m_cat.koopman_operator_, ref.fit(f, [np.vstack(xs)], [np.vstack(us)])) < 1e-9
    assert _rel(m_cat.koopman_operator_, m_list.koopman_operator_) > 1e-6


@pytest.mark.parametrize("alpha", [1e-6, 1e-3, 0.1])
def test_tikhonov(alpha, vdp_trajs):
    xs, us = vdp_trajs
    m = kf.EDMDc(kf.Polynomial(3), alpha=alpha).fit(xs, us)
    G, A, _ = ref.gram_cross(lambda Z: ref.polynomial(Z, 3), xs, us)
    assert _rel(m.koopman_operator_, np.linalg.solve(G + alpha * np.eye(len(G)), A)) < 1e-9


@pytest.mark.parametrize("rcond", [1e-12, 1e-4])
def test_rcond_truncation(rcond, vdp_trajs):
    xs, us = vdp_trajs
    f = lambda Z: ref.polynomial(Z, 3)  # noqa: E731
    G, A, _ = ref.gram_cross(f, xs, us)
    s = np.linalg.svd(G, compute_uv=False)
    expected_rank = int(np.sum(s > rcond * s[0]))
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        m = kf.EDMDc(kf.Polynomial(3), rcond=rcond).fit(xs, us)
    assert m.rank_ == expected_rank
    assert any(issubclass(x.category, kf.RankWarning) for x in w) == (expected_rank < len(G))
    assert _rel(m.koopman_operator_, ref.koopman(G, A, rcond)) < 1e-8


def test_rank_deficient_duplicate_features_warn(vdp_trajs):
    """Concat(Polynomial(2), Polynomial(2)) repeats the six quadratic monomials: rank 10 of 16."""
    xs, us = vdp_trajs
    d = kf.Concat(kf.Polynomial(2), kf.Polynomial(2))
    with pytest.warns(kf.RankWarning, match=r"rank 10 of 16"):
        m = kf.EDMDc(d).fit(xs, us)
    assert m.rank_ == 10
    f = lambda Z: ref.concat(Z, [lambda W: ref.polynomial(W, 2)] * 2)  # noqa: E731
    G, A, _ = ref.gram_cross(f, xs, us)
    assert _rel(m.koopman_operator_, ref.koopman(G, A)) < 1e-8


def test_rank_deficient_constant_input_warns(vdp_one):
    """u = 0 everywhere: the four monomials containing u vanish, rank 6 of 10."""
    X, _ = vdp_one
    U = np.zeros((len(X), 1))
    with pytest.warns(kf.RankWarning, match=r"rank 6 of 10"):
        m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    G, A, _ = ref.gram_cross(lambda Z: ref.polynomial(Z, 2), [X], [U])
    assert _rel(m.koopman_operator_, ref.koopman(G, A)) < 1e-8


def test_autonomous_system(vdp_one):
    X, _ = vdp_one
    m = kf.EDMDc(kf.Polynomial(3)).fit(X)
    f = lambda Z: ref.polynomial(Z, 3)  # noqa: E731
    K = ref.fit(f, [X], [np.zeros((len(X), 0))])
    assert m.nu_ == 0 and m.n_features_ == 10
    assert _rel(m.koopman_operator_, K) < 1e-9
    np.testing.assert_allclose(m.predict(X[:5]), f(X[:5]) @ K[:, 1:3], rtol=1e-10, atol=1e-12)
    assert m.predict(X[0]).shape == (2,)
    assert m.predict_input(X[:3]).shape == (3, 0)


# -- spectrum ------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def fitted(vdp_trajs):
    xs, us = vdp_trajs
    return kf.EDMDc(kf.Polynomial(3)).fit(xs, us)


def test_spectrum(fitted):
    m = fitted
    K, lam, xi, w = m.koopman_operator_, m.eigenvalues_, m.eigenvectors_, m.left_eigenvectors_
    q = m.n_features_
    assert lam.shape == (q,) and xi.shape == w.shape == (q, q)
    assert np.linalg.norm(K @ xi - xi * lam) < 1e-10 * np.linalg.norm(K)
    np.testing.assert_allclose(w @ xi, np.eye(q), atol=1e-10)
    np.testing.assert_allclose(np.linalg.norm(xi, axis=0), 1.0, rtol=1e-12)
    big = np.argmax(np.abs(xi), axis=0)
    top = xi[big, np.arange(q)]
    np.testing.assert_allclose(top.imag, 0.0, atol=1e-12)
    assert np.all(top.real > 0)
    # sorted like the numpy reference: nonincreasing modulus, then real, then imag part
    lam_ref, _, _ = ref.spectrum(K)
    np.testing.assert_allclose(lam, lam_ref, rtol=0, atol=1e-10)
    assert np.all(np.diff(np.abs(lam)) <= 1e-12)
    np.testing.assert_array_equal(m.modes_, w[:, m.selection_])
    # F = K B = sum_q xi_q lambda_q w_q* B
    np.testing.assert_allclose((xi * lam) @ m.modes_, K[:, m.selection_], atol=1e-10)
    # eigenfunctions
    x, u = np.array([[0.1, -0.3]]), np.array([[0.2]])
    np.testing.assert_allclose(m.eigenfunctions(x, u), m.transform(x, u) @ xi, rtol=1e-14)


# -- predictions ---------------------------------------------------------------------------------
def test_predictions_match_reference(case, vdp_trajs, test_points):
    _, d, f = case
    xs, us = vdp_trajs
    m = kf.EDMDc(d).fit(xs, us)
    G, A, _ = ref.gram_cross(f, xs, us)
    K = ref.koopman(G, A)
    tol = 1e-15 * np.linalg.cond(G) + 1e-12
    x, u = test_points
    lifted = f(np.hstack([x, u])) @ K[:, 1:4]
    p = m.predict(x, u)
    assert p.shape == (len(x), 2)
    np.testing.assert_allclose(p, lifted[:, :2], rtol=tol, atol=tol)
    p1 = m.predict(x[3], u[3])
    assert p1.shape == (2,)
    np.testing.assert_allclose(p1, p[3], rtol=1e-14, atol=1e-15)
    pi = m.predict_input(x, u)
    assert pi.shape == (len(x), 1)
    np.testing.assert_allclose(pi, lifted[:, 2:], rtol=tol, atol=tol)
    assert m.predict_input(x[0], u[0]).shape == (1,)
    assert m.predict_lifted(x, u).shape == (len(x), 3)
    # a 1-D u with one input per row of a batch
    np.testing.assert_allclose(m.predict(x, u[:, 0]), p, rtol=1e-15)
    # with another K
    K2 = K * 0.9
    np.testing.assert_allclose(
        m.with_koopman_operator(K2).predict_lifted(x, u), 0.9 * lifted, rtol=1e-12, atol=1e-12
    )


def test_simulate_matches_reference(fitted, vdp_trajs):
    xs, us = vdp_trajs
    K = ref.fit(lambda Z: ref.polynomial(Z, 3), xs, us)
    U = np.random.default_rng(5).uniform(-1, 1, (40, 1))
    sim = fitted.simulate([0.3, -0.2], U)
    assert sim.shape == (41, 2)
    np.testing.assert_allclose(
        sim,
        ref.simulate(K, lambda Z: ref.polynomial(Z, 3), [0.3, -0.2], U, [1, 2, 3]),
        rtol=1e-8,
        atol=1e-10,
    )
    # consistency with predict
    np.testing.assert_allclose(sim[1:], fitted.predict(sim[:-1], U), rtol=1e-13, atol=1e-14)


def test_with_koopman_operator(fitted):
    K2 = fitted.koopman_operator_ * 0.5
    m2 = fitted.with_koopman_operator(K2)
    np.testing.assert_array_equal(m2.koopman_operator_, K2)
    np.testing.assert_allclose(m2.eigenvalues_, ref.spectrum(K2)[0], atol=1e-10)
    # the original is untouched
    assert not np.array_equal(fitted.koopman_operator_, K2)
    x, u = np.array([0.2, 0.1]), np.array([0.3])
    np.testing.assert_allclose(m2.predict(x, u), 0.5 * fitted.predict(x, u), rtol=1e-13)


# -- pickling ------------------------------------------------------------------------------------
def test_pickle_round_trip(case, vdp_trajs, test_points):
    _, d, _ = case
    xs, us = vdp_trajs
    m = kf.EDMDc(d).fit(xs, us)
    _ = m.eigenvalues_  # the cached spectrum must not break pickling
    m2 = pickle.loads(pickle.dumps(m))
    for attr in ("koopman_operator_", "gram_", "cross_", "singular_values_", "selection_"):
        np.testing.assert_array_equal(getattr(m2, attr), getattr(m, attr))
    assert (m2.rank_, m2.n_pairs_, m2.nx_, m2.nu_) == (m.rank_, m.n_pairs_, m.nx_, m.nu_)
    x, u = test_points
    np.testing.assert_array_equal(m2.predict(x, u), m.predict(x, u))
    np.testing.assert_array_equal(m2.eigenvalues_, m.eigenvalues_)
    np.testing.assert_array_equal(m2.simulate(x[0], u[:5]), m.simulate(x[0], u[:5]))
    dX = [0.01 * np.random.default_rng(k).normal(size=x_.shape) for k, x_ in enumerate(xs)]
    np.testing.assert_array_equal(kf.delta_koopman(m2, dX), kf.delta_koopman(m, dX))
    # refit of the unpickled estimator
    m3 = pickle.loads(pickle.dumps(kf.EDMDc(d))).fit(xs, us)
    np.testing.assert_array_equal(m3.koopman_operator_, m.koopman_operator_)


# -- chunked fitting -----------------------------------------------------------------------------
@pytest.mark.parametrize("alpha", [None, 1e-4])
def test_gram_accumulator_chunk_and_merge(alpha, vdp_trajs):
    xs, us = vdp_trajs
    template = kf.EDMDc(kf.Polynomial(3), alpha=alpha)
    one_shot = kf.EDMDc(kf.Polynomial(3), alpha=alpha).fit(xs, us)
    a = kf.GramAccumulator(template, 2, 1).add(xs[0], us[0])
    b = kf.GramAccumulator(template, 2, 1).add([xs[1], xs[2]], [us[1], us[2]])
    b = pickle.loads(pickle.dumps(b))  # accumulators travel between processes
    a.merge(b)
    assert a.n_pairs == one_shot.n_pairs_
    m = a.to_model()
    assert _rel(m.gram_, one_shot.gram_) < 1e-13
    assert _rel(m.cross_, one_shot.cross_) < 1e-13
    assert _rel(m.koopman_operator_, one_shot.koopman_operator_) < 1e-10
    x, u = np.array([[0.1, 0.2], [-0.4, 0.3]]), np.array([[0.5], [-0.1]])
    np.testing.assert_allclose(m.predict(x, u), one_shot.predict(x, u), rtol=1e-10)
    m2 = pickle.loads(pickle.dumps(m))
    np.testing.assert_array_equal(m2.koopman_operator_, m.koopman_operator_)


def test_gram_accumulator_overlapping_chunks_of_one_trajectory(vdp_one):
    """Chunks sharing their boundary snapshot give exactly the pairs of the whole trajectory."""
    X, U = vdp_one
    acc = kf.GramAccumulator(kf.EDMDc(kf.Polynomial(2)), 2, 1)
    for lo, hi in [(0, 101), (100, 250), (249, 401)]:
        acc.add(X[lo:hi], U[lo:hi])
    full = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    assert acc.n_pairs == full.n_pairs_ == 400
    assert _rel(acc.to_model().koopman_operator_, full.koopman_operator_) < 1e-10


# -- user dictionaries ---------------------------------------------------------------------------
def _numpy_poly2():
    return kf.CustomDictionary(
        lambda Z: (ref.polynomial(Z, 2), ref.polynomial_jacobian(Z, 2)),
        hessian=lambda Z: ref.polynomial_hessian(Z, 2),
    )


def test_custom_dictionary_equals_builtin(vdp_trajs, test_points):
    xs, us = vdp_trajs
    mc = kf.EDMDc(_numpy_poly2()).fit(xs, us)
    mb = kf.EDMDc(kf.Polynomial(2)).fit(xs, us)
    assert _rel(mc.koopman_operator_, mb.koopman_operator_) < 1e-11
    x, u = test_points
    np.testing.assert_allclose(mc.predict(x, u), mb.predict(x, u), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(mc.eigenvalues_, mb.eigenvalues_, atol=1e-10)
    dX = [0.01 * np.random.default_rng(k).normal(size=x_.shape) for k, x_ in enumerate(xs)]
    assert _rel(kf.delta_koopman(mc, dX), kf.delta_koopman(mb, dX)) < 1e-9
    noise = kf.paper_uniform(0.1, [0.5, 0.5])
    sc = kf.NoiseSensitivity(mc, noise, estimator="second_order", n_samples=0)
    sb = kf.NoiseSensitivity(mb, noise, estimator="second_order", n_samples=0)
    assert _rel(sc.delta_koopman_, sb.delta_koopman_) < 1e-9
    np.testing.assert_allclose(
        sc.prediction_error(x, u), sb.prediction_error(x, u), rtol=1e-8, atol=1e-14
    )


def test_custom_dictionary_pickles_with_module_level_functions(vdp_one):
    X, U = vdp_one
    d = kf.CustomDictionary(_poly2_values_and_jacobian)
    m = kf.EDMDc(d).fit(X, U)
    m2 = pickle.loads(pickle.dumps(m))
    np.testing.assert_array_equal(m2.koopman_operator_, m.koopman_operator_)
    np.testing.assert_array_equal(m2.predict(X[:4], U[:4]), m.predict(X[:4], U[:4]))


def _poly2_values_and_jacobian(Z):
    return ref.polynomial(Z, 2), ref.polynomial_jacobian(Z, 2)


# -- the GIL -------------------------------------------------------------------------------------
def test_fit_releases_the_gil():
    """While two fits run in worker threads, a pure-Python thread keeps counting.

    If the fit held the GIL, no Python bytecode could run in any other thread between the moment
    the Rust core starts and the moment it returns; the counter thread records the clock at every
    step, so we require a recorded instant well inside every fit's interval (away from the Python
    wrapper's own validation at both ends)."""
    rng = np.random.default_rng(0)
    M = 400_000
    X = rng.uniform(-1, 1, (M, 2))
    U = rng.uniform(-1, 1, (M, 1))
    intervals, errors = [], []
    stop = threading.Event()
    stamps = []

    def count():
        while not stop.is_set():
            stamps.append(time.perf_counter())

    def work():
        try:
            t0 = time.perf_counter()
            kf.EDMDc(kf.Polynomial(4)).fit(X, U)
            intervals.append((t0, time.perf_counter()))
        except Exception as e:  # pragma: no cover - reported below
            errors.append(e)

    counter = threading.Thread(target=count)
    counter.start()
    workers = [threading.Thread(target=work) for _ in range(2)]
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    stop.set()
    counter.join()
    assert not errors
    s = np.array(stamps)
    for t0, t1 in intervals:
        lo, hi = t0 + 0.25 * (t1 - t0), t1 - 0.25 * (t1 - t0)
        inside = int(np.sum((s > lo) & (s < hi)))
        assert inside > 0, f"no Python progress during the middle half of a {t1 - t0:.3f} s fit"
