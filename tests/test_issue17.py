"""Issue 17's reproducers through the Python API, one regression test each: a clear
``KoopfastError`` (or a warning where the result is valid but should not pass silently), or the
right result."""

from __future__ import annotations

import pickle
import time

import koopfast as kf
import numpy as np
import pytest
from address_space import linux_only, run_limited
from koopfast.systems import collect_vanderpol


@pytest.fixture(scope="module")
def vdp():
    X, U = collect_vanderpol(400, rng=3)
    return X, U


NOISE = kf.UniformNoise(0.0, 0.01)


def _quick(f, seconds=5.0):
    t0 = time.perf_counter()
    out = f()
    assert time.perf_counter() - t0 < seconds
    return out


# -- High: the memory guard covers the deconvolved path -------------------------------------------
def test_deconvolved_blocks_count_in_the_memory_guard():
    X, U = collect_vanderpol(3000, rng=3)
    # Q = 455 and 1500 jackknife blocks: 1500 Q x Q sums twice and 1500 operators (7.2 GiB peak
    # before, past the limit).
    with pytest.raises(kf.ResourceLimitError, match=r"n_blocks = 1500, Q = 455"):
        _quick(lambda: kf.DeconvolvedEDMDc(kf.Polynomial(12), NOISE, n_blocks=1500).fit(X, U))


def test_huge_deconvolved_accumulator_is_refused_at_once():
    # Polynomial(40) on nz = 3: Q = 12,341 (ran on for minutes, memory growing)
    with pytest.raises(kf.ResourceLimitError, match=r"Q = 12341"):
        _quick(
            lambda: kf.DeconvolvedAccumulator(kf.DeconvolvedEDMDc(kf.Polynomial(40), NOISE), 2, 1),
            seconds=2.0,
        )


CHILD = """
import koopfast as kf
from koopfast.systems import collect_vanderpol
X, U = collect_vanderpol(3000, rng=3)
try:
    kf.DeconvolvedEDMDc(kf.Polynomial(12), kf.UniformNoise(0, 0.01), n_blocks=1500).fit(X, U)
except kf.KoopfastError as e:
    print("refused:", type(e).__name__)
"""


@linux_only
def test_deconvolved_blocks_under_an_address_space_limit():
    r = run_limited(CHILD)
    assert "refused: ResourceLimitError" in r.stdout


# -- Medium ---------------------------------------------------------------------------------------
def test_indefinite_deconvolved_gram_warns(vdp):
    X, U = vdp
    with pytest.warns(kf.DeconvolutionWarning, match=r"G_dec is indefinite: \d+ of its 20"):
        d = kf.DeconvolvedEDMDc(kf.Polynomial(3), kf.UniformNoise(0, 1e6)).fit(X, U)
    assert d.n_dropped_eigenvalues_ > 0
    m = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
    with pytest.warns(kf.DeconvolutionWarning, match="G_dec is indefinite"):
        kf.NoiseSensitivity(m, kf.UniformNoise(0, 1e6))


def test_moderate_noise_does_not_warn(vdp, recwarn):
    X, U = vdp
    d = kf.DeconvolvedEDMDc(kf.Polynomial(3), kf.UniformNoise(0, 0.05)).fit(X, U)
    assert d.n_dropped_eigenvalues_ == 0
    assert not [w for w in recwarn if issubclass(w.category, kf.DeconvolutionWarning)]


def test_correlated_sampled_noise_is_not_deconvolved(vdp):
    X, U = vdp
    s = np.random.default_rng(0).normal(size=(500, 1))
    correlated = kf.SampledNoise(0.01 * np.hstack([s, s + 0.1 * s[::-1]]))
    with pytest.raises(kf.UnsupportedError, match="coordinates 0 and 1 are correlated"):
        kf.DeconvolvedEDMDc(kf.Polynomial(2), correlated).fit(X, U)
    m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    with pytest.warns(kf.DeconvolutionWarning, match="correlated"):
        sens = kf.NoiseSensitivity(m, correlated)
    assert sens.estimator_ == "second_order"
    # independent columns are still deconvolved
    indep = kf.SampledNoise(0.01 * np.random.default_rng(1).normal(size=(500, 2)))
    assert kf.NoiseSensitivity(m, indep).estimator_ == "deconvolved"


def test_deconvolved_fit_must_match_the_model(vdp):
    X, U = vdp
    m = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
    same = kf.DeconvolvedEDMDc(kf.Polynomial(3), NOISE).fit(X, U)
    ok = kf.NoiseSensitivity(m, NOISE, deconvolved=same)
    np.testing.assert_array_equal(ok.clean_koopman_, same.koopman_operator_)
    # another noise model
    other_noise = kf.DeconvolvedEDMDc(kf.Polynomial(3), kf.UniformNoise(0, 0.02)).fit(X, U)
    with pytest.raises(kf.KoopfastError, match="another dictionary, noise model"):
        kf.NoiseSensitivity(m, NOISE, deconvolved=other_noise)
    # another dictionary of the same size Q = 20
    trig = kf.Concat(kf.Polynomial(2), kf.Trigonometric([1, 2]))
    m_trig = kf.EDMDc(trig).fit(X, U)
    if m_trig.n_features_ == m.n_features_:
        with pytest.raises(kf.KoopfastError, match="another dictionary"):
            kf.NoiseSensitivity(m_trig, NOISE, deconvolved=same)
    # other data with the same number of pairs
    X2, U2 = collect_vanderpol(400, rng=4)
    other_data = kf.DeconvolvedEDMDc(kf.Polynomial(3), NOISE).fit(X2, U2)
    with pytest.raises(kf.KoopfastError, match="other training data"):
        kf.NoiseSensitivity(m, NOISE, deconvolved=other_data)
    # the check survives pickling of the fit
    back = pickle.loads(pickle.dumps(other_data))
    with pytest.raises(kf.KoopfastError, match="other training data"):
        kf.NoiseSensitivity(m, NOISE, deconvolved=back)


def test_merged_chunks_match_the_model(vdp):
    X, U = vdp
    m = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
    acc = kf.DeconvolvedAccumulator(kf.DeconvolvedEDMDc(kf.Polynomial(3), NOISE), 2, 1)
    part = kf.DeconvolvedAccumulator(kf.DeconvolvedEDMDc(kf.Polynomial(3), NOISE), 2, 1)
    acc.add(X[:200], U[:200])
    part.add(X[200:], U[200:])
    acc.merge(pickle.loads(pickle.dumps(part)))
    # the chunks split one pair at the seam: the merged sums lack it, so hand the model the same
    # two trajectories
    m2 = kf.EDMDc(kf.Polynomial(3)).fit([X[:200], X[200:]], [U[:200], U[200:]])
    d = acc.to_model()
    kf.NoiseSensitivity(m2, NOISE, deconvolved=d)
    with pytest.raises(kf.KoopfastError):
        kf.NoiseSensitivity(m, NOISE, deconvolved=d)


def test_accumulator_of_chunks_smaller_than_the_blocks(vdp):
    X, U = vdp
    t = kf.DeconvolvedEDMDc(kf.Polynomial(2), NOISE)
    acc = kf.DeconvolvedAccumulator(t, 2, 1)
    xs = [X[k : k + 10] for k in range(0, 400, 10)]
    us = [U[k : k + 10] for k in range(0, 400, 10)]
    for x, u in zip(xs, us, strict=True):
        acc.add(x, u)
    d = acc.to_model()
    # the same trajectories in one fit: the same operator (K_dec does not depend on chunking)
    ref = kf.DeconvolvedEDMDc(kf.Polynomial(2), NOISE).fit(xs, us)
    np.testing.assert_allclose(d.koopman_operator_, ref.koopman_operator_, rtol=1e-9, atol=1e-12)
    # only the blocks that received pairs are in the jackknife
    assert d.jackknife_koopman_.shape[0] == d.block_pairs_.size >= 2
    assert d.block_pairs_.sum() == d.n_pairs_ == 360
    assert np.all(d.block_pairs_ > 0)


def test_grid_search_on_the_default_dictionary(vdp):
    sklearn = pytest.importorskip("sklearn.model_selection")
    X, U = vdp
    xs = [X[i * 40 : (i + 1) * 40] for i in range(10)]
    us = [U[i * 40 : (i + 1) * 40] for i in range(10)]
    search = sklearn.GridSearchCV(kf.EDMDc(), {"dictionary__degree": [1, 2, 3]}, cv=3)
    search.fit(xs, us)
    assert search.best_params_["dictionary__degree"] in (1, 2, 3)
    # set_params never mutates the shared default of the signature
    e = kf.EDMDc().set_params(dictionary__degree=5)
    assert e.dictionary.degree == 5
    assert kf.EDMDc().dictionary.degree == 3
    assert kf.DeconvolvedEDMDc().dictionary.degree == 3


def test_nested_parameter_of_none_is_a_clear_error():
    with pytest.raises(ValueError, match="noise is None"):
        kf.DeconvolvedEDMDc().set_params(noise__low=1.0)


def test_first_order_memory_estimate_is_not_inflated():
    # Q = 1,771 on nz = 3: the ensemble's estimate counted (S + 4) Q x Q matrices for S results
    # of Q x nz (1.0 GiB estimated, 8 x the real need).
    rng = np.random.default_rng(0)
    X, U = rng.uniform(-1, 1, (300, 2)), rng.uniform(-1, 1, (300, 1))
    m = kf.EDMDc(kf.Polynomial(20), alpha=1e-6).fit(X, U)
    assert m.n_features_ == 1771
    before = kf.memory_limit()
    try:
        kf.set_memory_limit("512M")
        s = kf.NoiseSensitivity(m, NOISE, estimator="first_order", n_samples=32)
        assert s.ensemble_.shape == (32, 1771, 3)
    finally:
        kf.set_memory_limit(before)


def _near_degenerate_model(vdp, gap):
    """A model whose K has eigenvalues 0.9 and 0.9 + gap at positions 2 and 3 of the spectrum."""
    X, U = vdp
    m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    q = m.n_features_
    rng = np.random.default_rng(5)
    lam = np.concatenate([[1.0, 0.95, 0.9 + gap, 0.9], np.linspace(0.5, 0.1, q - 4)])
    V = np.eye(q) + 0.1 * rng.normal(size=(q, q))
    K = V @ np.diag(lam) @ np.linalg.inv(V)
    return m.with_koopman_operator(K)


def test_truncation_splitting_a_near_degenerate_pair_warns(vdp):
    m = _near_degenerate_model(vdp, 2e-8)
    s = kf.NoiseSensitivity(m, NOISE, estimator="first_order", n_samples=0, gap_tol=1e-8)
    with pytest.warns(kf.ModalFallbackWarning, match="separates the near-equal eigenvalues"):
        s.error_matrix("modal", n_modes=3)
    # keeping both (or a well-separated cut) does not warn
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", kf.ModalFallbackWarning)
        s.error_matrix("modal", n_modes=4)
        s.error_matrix("modal", n_modes=2)


# -- Low ------------------------------------------------------------------------------------------
def test_on_inputs_must_be_a_bool(vdp):
    X, U = vdp
    m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    with pytest.raises(TypeError, match="on_inputs must be True or False"):
        kf.DeconvolvedEDMDc(kf.Polynomial(2), NOISE, on_inputs="no").fit(X, U)
    with pytest.raises(TypeError, match="on_inputs must be True or False"):
        kf.NoiseSensitivity(m, NOISE, on_inputs="no")
    kf.NoiseSensitivity(m, NOISE, on_inputs=np.bool_(False))


def test_accumulator_sizes_are_checked():
    t = kf.DeconvolvedEDMDc(kf.Polynomial(2), NOISE)
    with pytest.raises(TypeError, match="nx must be an integer"):
        kf.DeconvolvedAccumulator(t, 2.7, 1)
    with pytest.raises(TypeError, match="nu must be an integer"):
        kf.DeconvolvedAccumulator(t, 2, "2")
    with pytest.raises(kf.KoopfastError, match="nx must be a positive integer"):
        _quick(lambda: kf.DeconvolvedAccumulator(t, 2**40, 1))


def test_template_changes_after_building_do_not_leak(vdp):
    X, U = vdp
    t = kf.DeconvolvedEDMDc(kf.Polynomial(2), NOISE)
    acc = kf.DeconvolvedAccumulator(t, 2, 1)
    acc.add(X, U)
    t.set_params(dictionary=kf.Polynomial(3), n_blocks=5)
    d = acc.to_model()
    assert d.dictionary == kf.Polynomial(2) and d.n_blocks == 20 and d.n_features_ == 10
    t2 = kf.EDMDc(kf.Polynomial(2))
    g = kf.GramAccumulator(t2, 2, 1)
    g.add(X, U)
    t2.set_params(dictionary=kf.Polynomial(3))
    e = g.to_model()
    assert e.dictionary == kf.Polynomial(2) and e.n_features_ == 10


def test_long_modal_horizon_of_a_stable_model(vdp):
    X, U = vdp
    m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    stable = m.with_koopman_operator(0.5 * m.koopman_operator_)
    s = kf.NoiseSensitivity(stable, NOISE, estimator="first_order", n_samples=0)
    for n in (3 * 2**61, 2**63 - 1):
        d = s.error_matrix("modal", horizon=n)  # was a false overflow
        np.testing.assert_array_equal(d, s.error_matrix("direct", horizon=n))
    unstable = m.with_koopman_operator(3.0 * m.koopman_operator_)
    s = kf.NoiseSensitivity(unstable, NOISE, estimator="first_order", n_samples=0)
    with pytest.raises(kf.NumericalError, match=r"n lambda_0\^\(n-1\) exceeds") as e:
        s.error_matrix("modal", horizon=10**6)
    assert "lambda_0^n - lambda_0^n" not in str(e.value)


def test_second_order_without_hessian_says_what_happens(vdp):
    X, U = vdp

    def feats(Z):
        T, nz = Z.shape
        psi = np.hstack([np.ones((T, 1)), Z, Z**2])
        jac = np.zeros((T, 1 + 2 * nz, nz))
        for i in range(nz):
            jac[:, 1 + i, i] = 1.0
            jac[:, 1 + nz + i, i] = 2 * Z[:, i]
        return psi, jac

    m = kf.EDMDc(kf.CustomDictionary(feats)).fit(X, U)
    with pytest.raises(kf.KoopfastError, match="needs second derivatives") as e:
        kf.NoiseSensitivity(m, NOISE, estimator="second_order")
    assert "replaced" not in str(e.value)
    assert "use estimator='first_order'" in str(e.value)


def test_memory_limit_argument_types():
    before = kf.memory_limit()
    try:
        with pytest.raises(TypeError, match="got True"):
            kf.set_memory_limit(True)
        with pytest.raises(kf.KoopfastError, match="positive number of bytes, got -1"):
            kf.set_memory_limit(-1)
        kf.set_memory_limit(2**64)  # beyond the address space: no limit
        assert kf.memory_limit() == 2**64 - 1
        kf.set_memory_limit(np.int64(1 << 30))
        assert kf.memory_limit() == 1 << 30
    finally:
        kf.set_memory_limit(before)


def test_gaussian_rbf_epsilon_range_message():
    with pytest.raises(kf.KoopfastError, match=r"epsilon\^2 a positive finite number.*got 1e200"):
        kf.RadialBasis(np.zeros((2, 3)), kind="gaussian", epsilon=1e200).build(3)


def test_complex_custom_features_are_refused(vdp):
    X, U = vdp

    def feats(Z):
        T, nz = Z.shape
        psi = np.hstack([np.ones((T, 1)), Z, np.exp(1j * Z[:, :1])])
        jac = np.zeros((T, 2 + nz, nz))
        return psi, jac

    with pytest.raises(TypeError, match="Psi must be an array of real numbers"):
        kf.EDMDc(kf.CustomDictionary(feats)).fit(X, U)


def test_duplicate_selection_is_refused(vdp):
    X, U = vdp

    def feats(Z):
        T, nz = Z.shape
        jac = np.zeros((T, 1 + nz, nz))
        for i in range(nz):
            jac[:, 1 + i, i] = 1.0
        return np.hstack([np.ones((T, 1)), Z]), jac

    with pytest.raises(kf.KoopfastError, match="selection lists feature 1 twice"):
        kf.EDMDc(kf.CustomDictionary(feats, selection=[1, 1, 3])).fit(X, U)


def test_read_rosbag_dt_must_be_a_number(tmp_path):
    from koopfast.robot.rosbag import read_rosbag

    with pytest.raises(TypeError, match="dt must be a number of seconds"):
        read_rosbag(tmp_path / "missing.bag", dt="0.1")


def test_bag_incomplete_error_pickles():
    from koopfast.robot.rosbag import BagIncompleteError

    e = BagIncompleteError("a.bag", {"/odom": (3, 5)}, "metadata.yaml")
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is BagIncompleteError
    assert (back.path, back.counts, back.source, back.read, back.expected) == (
        "a.bag",
        {"/odom": (3, 5)},
        "metadata.yaml",
        3,
        5,
    )
    assert str(back) == str(e)


# -- Round 2: one home per rule, state in the core ------------------------------------------------
def test_delta_koopman_shape_is_the_cores_rule_for_both_dictionaries(vdp):
    """The shape of ``delta_koopman`` is checked once (``FittedModel::selected_columns``), for a
    built-in dictionary and for a user one (whose features Python evaluates) alike."""
    X, U = vdp

    def feats(Z):
        T, nz = Z.shape
        jac = np.zeros((T, 1 + 2 * nz, nz))
        for i in range(nz):
            jac[:, 1 + i, i] = 1.0
            jac[:, 1 + nz + i, i] = 2 * Z[:, i]
        return np.hstack([np.ones((T, 1)), Z, Z**2]), jac

    built_in = kf.EDMDc(kf.Polynomial(2)).fit(X, U)  # Q = 10
    custom = kf.EDMDc(kf.CustomDictionary(feats, selection=[1, 2, 3])).fit(X, U)  # Q = 7
    for m, q in ((built_in, 10), (custom, 7)):
        with pytest.raises(
            kf.ShapeError, match=rf"delta_koopman must be \({q}, {q}\), got \(3, 3\)"
        ):
            m.prediction_error(X[:2], U[:2], np.zeros((3, 3)))
        # The right shape: Psi(z) dK B[:, :nx], against numpy.
        dk = np.random.default_rng(0).normal(size=(q, q))
        want = m.transform(X[:5], U[:5]) @ dk[:, m.selection_[:2]]
        np.testing.assert_allclose(m.prediction_error(X[:5], U[:5], dk), want, rtol=1e-12)
    # A user dictionary's own prediction goes through the same core product.
    want = custom.transform(X[:5], U[:5]) @ custom.koopman_operator_[:, [1, 2]]
    np.testing.assert_allclose(custom.predict(X[:5], U[:5]), want, rtol=1e-12)


@pytest.mark.parametrize(
    "kw,match",
    [({"rcond": 1.5}, r"rcond must be in \[0, 1\)"), ({"alpha": -1.0}, "alpha must be a positive")],
)
def test_accumulators_refuse_a_bad_regularization_at_once(kw, match):
    """The core's rule, called when the accumulator is built (not only at to_model)."""
    with pytest.raises(kf.KoopfastError, match=match):
        kf.GramAccumulator(kf.EDMDc(kf.Polynomial(2), **kw), 2, 1)
    with pytest.raises(kf.KoopfastError, match=match):
        kf.DeconvolvedAccumulator(kf.DeconvolvedEDMDc(kf.Polynomial(2), NOISE, **kw), 2, 1)
    with pytest.raises(TypeError, match="rcond must be a real number"):
        kf.EDMDc(kf.Polynomial(2), rcond=True).fit(np.zeros((5, 2)), np.zeros((5, 1)))


def test_estimator_name_is_checked_by_the_core_before_any_work(vdp):
    X, U = vdp
    m = kf.EDMDc(kf.Polynomial(2)).fit(X, U)
    with pytest.raises(kf.KoopfastError, match="estimator must be one of 'deconvolved'"):
        _quick(lambda: kf.NoiseSensitivity(m, "estimate", estimator="third_order"), 1.0)
    with pytest.raises(TypeError, match="estimator must be a string"):
        kf.NoiseSensitivity(m, NOISE, estimator=2)


def test_gram_accumulator_state_is_the_cores(vdp):
    """The core accumulator owns its dictionary and layout; its pickled state round-trips, a
    state without an identity (older) takes its dictionary's, one of another layout is refused."""
    X, U = vdp
    acc = kf.GramAccumulator(kf.EDMDc(kf.Polynomial(2)), 2, 1).add(X, U)
    fn, args = acc._acc.__reduce__()
    dictionary, nx, nu, g, a, n, identity = args
    assert (nx, nu, n) == (2, 1, len(X) - 1) and identity is not None
    back = pickle.loads(pickle.dumps(acc))
    np.testing.assert_array_equal(
        back.to_model().koopman_operator_, acc.to_model().koopman_operator_
    )
    older = fn(dictionary, nx, nu, g, a, n, None)
    older.merge(acc._acc)
    assert older.n_pairs == 2 * n
    with pytest.raises(kf.KoopfastError, match="nx = 1 vs 2"):
        fn(dictionary, 1, 2, g, a, n, identity)
    with pytest.raises(kf.ShapeError, match=r"g_sum and a_sum must be \(10, 10\)"):
        fn(dictionary, nx, nu, g[:3, :3], a, n, None)
    # An empty accumulator of another layout does not merge.
    with pytest.raises(kf.KoopfastError, match="nx = 2 vs 1"):
        acc.merge(kf.GramAccumulator(kf.EDMDc(kf.Polynomial(2)), 1, 2))
