"""Tests of koopfast.noise: noise models, their moments and add_noise."""

from __future__ import annotations

import dataclasses
import importlib

import numpy as np
import pytest

N = importlib.import_module("koopfast.noise")
N_DRAWS = 200_000


def _check_moments(noise, rng, n=N_DRAWS, tol_sigma=5.0):
    x = noise.sample(n, rng)
    assert x.shape == (n, noise.nx)
    sd = np.sqrt(np.diag(noise.covariance))
    # sample mean within tol_sigma standard errors
    assert np.all(np.abs(x.mean(0) - noise.mean) <= tol_sigma * sd / np.sqrt(n) + 1e-15)
    emp_cov = np.cov(x, rowvar=False, bias=True).reshape(noise.nx, noise.nx)
    scale = np.outer(sd, sd)
    np.testing.assert_allclose(emp_cov, noise.covariance, atol=0.02 * scale.max() + 1e-15)
    return x


def test_uniform_moments_formula_and_sampling():
    u = N.UniformNoise([0.0, -1.0, 2.0], [0.5, 3.0, 2.0])
    assert u.nx == 3
    np.testing.assert_allclose(u.mean, [0.25, 1.0, 2.0])
    np.testing.assert_allclose(u.covariance, np.diag([0.25 / 12, 16 / 12, 0.0]))
    x = _check_moments(u, np.random.default_rng(0))
    assert np.all(x >= u.low) and np.all(x <= u.high)
    np.testing.assert_array_equal(x[:, 2], 2.0)  # degenerate interval = constant offset


def test_uniform_broadcasting_and_batch_shape():
    u = N.UniformNoise(0.0, [1.0, 2.0])
    np.testing.assert_array_equal(u.low, [0.0, 0.0])
    assert u.sample((4, 5), 1).shape == (4, 5, 2)
    s = N.UniformNoise(0.0, 1.0)
    assert s.nx == 1 and s.mean.shape == (1,) and s.covariance.shape == (1, 1)
    e = s.expand(3)
    assert e.nx == 3
    np.testing.assert_allclose(e.covariance, np.eye(3) / 12)
    with pytest.raises(ValueError, match="expand"):
        u.expand(3)


def test_gaussian_moments():
    g = N.GaussianNoise([1.0, -2.0], [0.5, 2.0])
    np.testing.assert_allclose(g.mean, [1.0, -2.0])
    np.testing.assert_allclose(g.covariance, np.diag([0.25, 4.0]))
    x = _check_moments(g, np.random.default_rng(1))
    # Gaussian, not uniform: kurtosis near 3
    z = (x[:, 0] - 1.0) / 0.5
    assert abs(np.mean(z**4) - 3.0) < 0.1
    zero = N.GaussianNoise(0.0, 0.0)
    np.testing.assert_array_equal(zero.sample(10, 0), 0.0)


def test_sampled_noise_moments_and_resampling():
    rng = np.random.default_rng(2)
    base = rng.normal(size=(500, 2)) @ np.array([[1.0, 0.5], [0.0, 0.3]]) + [0.2, -0.1]
    s = N.SampledNoise(base)
    assert s.nx == 2
    np.testing.assert_allclose(s.mean, base.mean(0))
    np.testing.assert_allclose(s.covariance, np.cov(base, rowvar=False, bias=True))
    assert abs(s.covariance[0, 1]) > 0.1  # keeps correlations
    draws = s.sample(N_DRAWS, rng)
    # every draw is one of the rows
    rows = {tuple(r) for r in base}
    assert all(tuple(r) in rows for r in draws[:1000])
    np.testing.assert_allclose(draws.mean(0), s.mean, atol=5 * 1.2 / np.sqrt(N_DRAWS))
    np.testing.assert_allclose(np.cov(draws, rowvar=False), s.covariance, atol=0.02)
    assert s.sample((3, 4), 0).shape == (3, 4, 2)
    one = N.SampledNoise(np.array([1.0, 2.0, 3.0]))
    assert one.nx == 1 and one.mean[0] == pytest.approx(2.0)
    assert one.covariance[0, 0] == pytest.approx(2 / 3)


def test_paper_uniform():
    x0 = np.array([0.5, -0.8])
    n = N.paper_uniform(0.2, np.abs(x0))
    assert isinstance(n, N.UniformNoise)
    np.testing.assert_allclose(n.low, 0.0)
    np.testing.assert_allclose(n.high, [0.1, 0.16])
    np.testing.assert_allclose(n.mean, [0.05, 0.08])
    np.testing.assert_allclose(np.diag(n.covariance), np.array([0.1, 0.16]) ** 2 / 12)
    robot = N.paper_uniform(0.5, [2.0, 2.0, 0.0])
    x = robot.sample(1000, 0)
    np.testing.assert_array_equal(x[:, 2], 0.0)
    assert x[:, :2].min() >= 0 and x[:, :2].max() <= 1.0
    with pytest.raises(ValueError, match="scale"):
        N.paper_uniform(0.2, [-1.0, 1.0])
    with pytest.raises(ValueError, match="c must"):
        N.paper_uniform(-0.1, [1.0])


def test_add_noise_array_and_list():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(1000, 3))
    noise = N.GaussianNoise([0.0, 1.0, 0.0], [0.1, 0.1, 0.0])
    Xn = N.add_noise(X, noise, 4)
    assert isinstance(Xn, np.ndarray) and Xn.shape == X.shape
    np.testing.assert_array_equal(Xn[:, 2], X[:, 2])
    assert abs((Xn - X)[:, 1].mean() - 1.0) < 0.02
    # reproducible, and the input is not modified
    X_copy = X.copy()
    np.testing.assert_array_equal(N.add_noise(X, noise, 4), Xn)
    np.testing.assert_array_equal(X, X_copy)
    # list in, list out; return_noise gives the realization
    trajs = [X[:400], X[400:]]
    out, dX = N.add_noise(trajs, noise, 5, return_noise=True)
    assert isinstance(out, list) and [o.shape for o in out] == [(400, 3), (600, 3)]
    for o, x, d in zip(out, trajs, dX, strict=True):
        np.testing.assert_allclose(o - x, d)
    # a single-state model is broadcast independently over the columns
    one = N.UniformNoise(0.0, 1.0)
    _, d = N.add_noise(X, one, 6, return_noise=True)
    assert d.shape == X.shape
    assert not np.allclose(d[:, 0], d[:, 1])
    assert d.min() >= 0 and d.max() <= 1


def test_add_noise_shape_errors():
    with pytest.raises(ValueError, match="columns"):
        N.add_noise(np.zeros((5, 3)), N.GaussianNoise([0, 0], [1, 1]), 0)
    with pytest.raises(ValueError, match=r"\(T, nx\)"):
        N.add_noise(np.zeros(5), N.GaussianNoise(0, 1), 0)
    with pytest.raises(TypeError, match="noise model"):
        N.add_noise(np.zeros((5, 2)), "gaussian", 0)


@pytest.mark.parametrize(
    ("factory", "match"),
    [
        (lambda: N.UniformNoise([0.0, 1.0], [1.0, 0.5]), "high >= low"),
        (lambda: N.UniformNoise([0.0, np.nan], 1.0), "finite"),
        (lambda: N.UniformNoise([0.0, 0.0], [1.0, 1.0, 1.0]), "broadcast"),
        (lambda: N.GaussianNoise(0.0, -1.0), "std >= 0"),
        (lambda: N.GaussianNoise(np.inf, 1.0), "finite"),
        (lambda: N.GaussianNoise(np.zeros((2, 2)), 1.0), "1-D"),
        (lambda: N.SampledNoise(np.zeros((0, 2))), "shape"),
        (lambda: N.SampledNoise(np.zeros((2, 2, 2))), "shape"),
        (lambda: N.SampledNoise(np.array([[0.0, np.nan]])), "finite"),
    ],
)
def test_validation(factory, match):
    with pytest.raises(ValueError, match=match):
        factory()


def test_models_are_frozen():
    u = N.UniformNoise(0.0, [1.0, 2.0])
    with pytest.raises(dataclasses.FrozenInstanceError):
        u.low = np.zeros(2)
    with pytest.raises(ValueError):
        u.high[0] = 5.0  # read-only array
    with pytest.raises(ValueError, match="non-negative"):
        u.sample(-1, 0)


# -- one description per noise model, owned by the core (issue 17) --------------------------------
def _models():
    rng = np.random.default_rng(8)
    return [
        N.UniformNoise([0.0, -1.0], [1.0, 2.0]),
        N.GaussianNoise(0.5, [0.1, 0.2]),
        N.SampledNoise(rng.normal(size=(50, 2))),
        N.paper_uniform(0.2, [1.0, 0.5]),
    ]


@pytest.mark.parametrize("model", _models(), ids=["uniform", "gaussian", "samples", "paper"])
def test_noise_pickles_and_fingerprints_through_the_core_spec(model):
    import pickle

    again = pickle.loads(pickle.dumps(model))
    assert type(again) is type(model)
    kind, params = model.core.spec
    assert again.core.spec[0] == kind
    for name, value in params.items():
        np.testing.assert_array_equal(again.core.spec[1][name], value)
        np.testing.assert_array_equal(getattr(model, name), value)  # attributes read the spec
    assert again.fingerprint == model.fingerprint
    np.testing.assert_array_equal(again.sample(7, 3), model.sample(7, 3))
    np.testing.assert_array_equal(again.covariance, model.covariance)
    twice = pickle.loads(pickle.dumps(model.core))
    assert twice.fingerprint == model.fingerprint


def test_noise_fingerprints_tell_models_apart():
    fps = {
        N.UniformNoise(0.0, 1.0).fingerprint,
        N.UniformNoise(0.0, 2.0).fingerprint,
        N.UniformNoise([0.0, 0.0], 1.0).fingerprint,
        N.GaussianNoise(0.0, 1.0).fingerprint,
        N.SampledNoise([0.0, 1.0]).fingerprint,
    }
    assert len(fps) == 5
    assert N.UniformNoise(0.0, 1.0).fingerprint == N.UniformNoise(0, [1.0]).fingerprint


def test_sampling_is_the_cores_and_reproducible():
    """sample draws through the core's stream keyed by one integer taken from rng: the same seed
    (or a generator in the same state) gives the same draws; each call advances a generator."""
    u = N.UniformNoise([0.0, -1.0], [1.0, 2.0])
    np.testing.assert_array_equal(u.sample(5, 7), u.sample(5, 7))
    seed = int(np.random.default_rng(7).integers(0, 2**64, dtype=np.uint64))
    np.testing.assert_array_equal(u.sample((5,), 7), u.core.sample([5], seed))
    g1, g2 = np.random.default_rng(3), np.random.default_rng(3)
    a, b = u.sample(4, g1), u.sample(4, g2)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(u.sample(4, g1), a)
    X = np.zeros((6, 2))
    np.testing.assert_array_equal(N.add_noise(X, u, 11), N.add_noise(X, u, 11))
    assert u.sample(3, 0).flags.writeable


def test_expand_is_the_cores():
    g = N.GaussianNoise(1.0, 0.5).expand(3)
    assert isinstance(g, N.GaussianNoise) and g.nx == 3
    np.testing.assert_array_equal(g.std, [0.5, 0.5, 0.5])
    with pytest.raises(ValueError, match="one column per state"):
        N.SampledNoise([0.0, 1.0]).expand(2)
    with pytest.raises(ValueError, match="cannot expand"):
        N.UniformNoise([0.0, 0.0], 1.0).expand(0)


# -- Laplace noise ---------------------------------------------------------------------------------
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_laplace_draws_follow_the_laplace_law(seed):
    """Sample moments of the core's draws against the Laplace law: mean, variance 2 b^2,
    E|e - m| = b, kurtosis 6, odd central moments 0, and the CDF (Kolmogorov-Smirnov)."""
    mean, b = np.array([0.3, -1.0]), np.array([0.5, 2.0])
    noise = N.LaplaceNoise(mean, b)
    np.testing.assert_allclose(noise.covariance, np.diag(2 * b**2))
    n = N_DRAWS
    x = noise.sample(n, seed)
    d = (x - mean) / b  # standard Laplace: E d^2 = 2, E d^4 = 24, E|d| = 1, E d^3 = 0
    se = lambda v: 5 * np.sqrt(v / n)  # noqa: E731  (five standard errors of a mean)
    assert np.all(np.abs(d.mean(0)) < se(2.0))
    assert np.all(np.abs((d**2).mean(0) - 2.0) < se(24.0 - 4.0))
    assert np.all(np.abs(np.abs(d).mean(0) - 1.0) < se(1.0))
    assert np.all(np.abs((d**3).mean(0)) < se(720.0))
    kurt = (d**4).mean(0) / (d**2).mean(0) ** 2
    assert np.all(np.abs(kurt - 6.0) < 0.35), kurt
    for c in range(2):
        s = np.sort(d[:, c])
        cdf = np.where(s < 0, 0.5 * np.exp(np.minimum(s, 0)), 1 - 0.5 * np.exp(-np.maximum(s, 0)))
        ks = np.max(np.abs(cdf - (np.arange(1, n + 1) - 0.5) / n))
        assert ks < 1.63 / np.sqrt(n) + 0.5 / n  # the 1 % critical value
    np.testing.assert_array_equal(noise.sample(5, seed), noise.sample(5, seed))


def test_laplace_pickles_broadcasts_and_expands():
    import pickle

    lap = N.LaplaceNoise(0.0, [0.1, 0.2])
    np.testing.assert_array_equal(lap.mean, [0.0, 0.0])
    np.testing.assert_array_equal(lap.scale, [0.1, 0.2])
    again = pickle.loads(pickle.dumps(lap))
    assert isinstance(again, N.LaplaceNoise) and again.fingerprint == lap.fingerprint
    np.testing.assert_array_equal(again.sample(9, 4), lap.sample(9, 4))
    assert N.LaplaceNoise(0.0, 0.1).fingerprint != N.GaussianNoise(0.0, 0.1).fingerprint
    e = N.LaplaceNoise(0.5, 0.1).expand(3)
    assert isinstance(e, N.LaplaceNoise) and e.nx == 3
    np.testing.assert_allclose(e.covariance, 0.02 * np.eye(3))
    assert "LaplaceNoise" in repr(lap)
    import koopfast as kf

    assert kf.LaplaceNoise is N.LaplaceNoise


@pytest.mark.parametrize(
    ("args", "match"),
    [
        ((0.0, 0.0), r"scale > 0, got scale\[0\] = 0"),
        ((0.0, [0.1, -1.0]), r"scale > 0, got scale\[1\] = -1"),
        ((0.0, np.nan), "scale has a NaN"),
        ((np.nan, 1.0), "mean has a NaN"),
        ((np.zeros((2, 2)), 1.0), "mean must be a scalar or a 1-D array"),
        (([0.0, 0.0], [1.0, 1.0, 1.0]), r"mean \(length 2\) and scale \(length 3\)"),
    ],
)
def test_laplace_bad_parameters_name_the_argument(args, match):
    with pytest.raises(N._core.KoopfastError, match=match):
        N.LaplaceNoise(*args)
    with pytest.raises(TypeError, match="scale"):
        N.LaplaceNoise(0.0, "wide")
