"""Dictionaries: values against the numpy reference, Jacobians and Hessians against finite
differences, feature counts and the selection of ``z`` inside ``Psi(z)``."""

from __future__ import annotations

from math import comb

import koopfast as kf
import numpy as np
import pytest
import reference as ref


@pytest.fixture(scope="module")
def Z():
    """Evaluation points (25, 3) away from the RBF centers (thin plate is smooth there)."""
    return np.random.default_rng(3).uniform(-1.2, 1.2, (25, 3))


def _built(d, nz=3):
    return d.build(nz)


def test_values_match_reference(case, Z):
    _, d, f = case
    out = _built(d).evaluate(Z)
    np.testing.assert_allclose(out.values, f(Z), rtol=1e-13, atol=1e-13)
    assert out.jacobian is None and out.hessian is None


def test_jacobian_matches_finite_differences(case, Z):
    _, d, f = case
    out = _built(d).evaluate(Z, jacobian=True)
    jac = out.jacobian
    assert jac.shape == (len(Z), f(Z).shape[1], 3)
    np.testing.assert_allclose(jac, ref.fd_jacobian(f, Z), rtol=1e-7, atol=1e-8)


def test_hessian_matches_finite_differences(case, Z):
    _, d, f = case
    dic = _built(d)
    out = dic.evaluate(Z, jacobian=True, hessian=True)
    h = out.hessian
    q = f(Z).shape[1]
    assert h.shape == (len(Z), q, 3, 3)
    np.testing.assert_allclose(h, np.swapaxes(h, 2, 3), rtol=0, atol=1e-12)
    # second differences of the reference values
    np.testing.assert_allclose(h, ref.fd_hessian(f, Z), rtol=1e-5, atol=1e-5)
    # central differences of the library's own (already checked) Jacobian: tighter
    hh = 1e-5
    jac = lambda W: dic.evaluate(W, jacobian=True).jacobian  # noqa: E731
    fd = np.stack([(jac(Z + e) - jac(Z - e)) / (2 * hh) for e in np.eye(3) * hh], axis=3)
    np.testing.assert_allclose(h, fd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("nz,degree", [(1, 1), (2, 3), (3, 3), (5, 2), (4, 4)])
def test_polynomial_count_and_order(nz, degree):
    d = kf.Polynomial(degree).build(nz)
    assert d.n_features == comb(nz + degree, degree)
    z = np.random.default_rng(nz + degree).normal(size=(6, nz))
    np.testing.assert_allclose(d.evaluate(z).values, ref.polynomial(z, degree), rtol=1e-13)
    assert list(d.selection) == list(range(1, nz + 1))


def test_trigonometric_unicycle_layout():
    """z = [x, y, theta, v, omega], angles=[2], multipliers=[3, 4]: v cos(theta) sits where the
    docstring says."""
    d = kf.Trigonometric(angles=[2], multipliers=[3, 4]).build(5)
    assert d.n_features == 1 + 5 + 2 + 4
    z = np.array([[0.3, -0.2, 0.7, 1.5, -0.4]])
    psi = d.evaluate(z).values[0]
    s, c = np.sin(0.7), np.cos(0.7)
    np.testing.assert_allclose(
        psi, [1, *z[0], s, c, s * 1.5, c * 1.5, s * -0.4, c * -0.4], rtol=1e-15
    )


def test_trigonometric_multiplier_that_is_an_angle(Z):
    """``sin(z_0) * z_0``: a multiplier may also be an angle."""
    d = kf.Trigonometric(angles=[0, 1], multipliers=[2, 0]).build(3)
    f = lambda W: ref.trigonometric(W, [0, 1], [2, 0])  # noqa: E731
    out = d.evaluate(Z, jacobian=True, hessian=True)
    np.testing.assert_allclose(out.values, f(Z), rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(out.jacobian, ref.fd_jacobian(f, Z), rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(out.hessian, ref.fd_hessian(f, Z), rtol=1e-5, atol=1e-5)


def test_radial_basis_at_a_center():
    """Thin plate r^2 ln r is 0 with zero gradient at r = 0; gaussian is 1 there."""
    c = np.array([[0.2, -0.1, 0.4]])
    tps = kf.RadialBasis(c, kind="thin_plate").build(3).evaluate(c, jacobian=True)
    assert tps.values[0, -1] == 0.0
    np.testing.assert_array_equal(tps.jacobian[0, -1], 0.0)
    gau = kf.RadialBasis(c, kind="gaussian", epsilon=2.0).build(3).evaluate(c)
    assert gau.values[0, -1] == 1.0


def test_concat_counts():
    c = np.zeros((3, 3))
    d = kf.Concat(kf.Polynomial(2), kf.RadialBasis(c, kind="gaussian")).build(3)
    assert d.n_features == 10 + 3
    assert list(d.selection) == [1, 2, 3]


def test_dictionary_equality_and_repr():
    assert kf.Polynomial(2) == kf.Polynomial(2)
    assert kf.Polynomial(2) != kf.Polynomial(3)
    assert hash(kf.Trigonometric([1], [2])) == hash(kf.Trigonometric([1], [2]))
    assert "degree=2" in repr(kf.Polynomial(2))


def test_model_dictionary_evaluate_and_transform(vdp_one, test_points):
    X, U = vdp_one
    m = kf.EDMDc(kf.Polynomial(3)).fit(X, U)
    x, u = test_points
    Zq = np.hstack([x, u])
    out = m.dictionary_.evaluate(Zq, jacobian=True, hessian=True)
    tol = {"rtol": 1e-13, "atol": 1e-15}
    np.testing.assert_allclose(out.values, ref.polynomial(Zq, 3), **tol)
    np.testing.assert_allclose(out.jacobian, ref.polynomial_jacobian(Zq, 3), **tol)
    np.testing.assert_allclose(out.hessian, ref.polynomial_hessian(Zq, 3), **tol)
    np.testing.assert_allclose(m.transform(x, u), ref.polynomial(Zq, 3), rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(m.transform(x[0], u[0]), ref.polynomial(Zq[:1], 3)[0], rtol=1e-13)
    # z = Psi(z) B
    np.testing.assert_allclose(m.transform(x, u) @ m.B_, Zq, rtol=0, atol=0)


def test_reference_polynomial_derivatives_are_right():
    """The reference's analytic polynomial derivatives (used by CustomDictionary tests) vs FD."""
    Z = np.random.default_rng(0).normal(size=(7, 3))
    f = lambda W: ref.polynomial(W, 3)  # noqa: E731
    np.testing.assert_allclose(
        ref.polynomial_jacobian(Z, 3), ref.fd_jacobian(f, Z), rtol=1e-7, atol=1e-7
    )
    np.testing.assert_allclose(
        ref.polynomial_hessian(Z, 3), ref.fd_hessian(f, Z), rtol=1e-5, atol=1e-5
    )


# -- one description per dictionary, owned by the core (issue 17) ---------------------------------
def _value_of_name(name: str, env: dict[str, float]) -> float:
    """The value a feature name describes: "1", a product of coordinate names, sin(.)/cos(.)."""
    if name == "1":
        return 1.0
    v = 1.0
    for f in name.split(" "):
        if f.startswith(("sin(", "cos(")):
            v *= (np.sin if f.startswith("sin") else np.cos)(env[f[4:-1]])
        else:
            v *= env[f]
    return v


@pytest.mark.parametrize(
    "d",
    [
        kf.Polynomial(3),
        kf.Trigonometric(angles=[0, 2], multipliers=[1, 0]),
        kf.Concat(kf.Polynomial(2), kf.Trigonometric([1], [2])),
    ],
)
def test_core_feature_names_name_the_features(d):
    """The names come from the core; each names the value the core computes at its position."""
    names = ["a", "b", "c"]
    got = d.feature_names(names)
    z = np.random.default_rng(4).normal(size=(1, 3))
    values = d.build(3).evaluate(z).values[0]
    assert len(got) == len(values) == len(set(got))
    env = dict(zip(names, z[0], strict=True))
    np.testing.assert_allclose([_value_of_name(n, env) for n in got], values, rtol=1e-13)


def test_rbf_feature_names():
    d = kf.Concat(kf.Polynomial(1), kf.RadialBasis(np.zeros((2, 2)), kind="gaussian"))
    assert d.feature_names(["p", "q"]) == ["1", "p", "q", "rbf0", "rbf1"]
    with pytest.raises(kf.KoopfastError, match="no feature names"):
        kf.CustomDictionary(lambda z: (z, z)).feature_names(["p"])


@pytest.mark.parametrize(
    "d",
    [
        kf.Polynomial(3),
        kf.Trigonometric(angles=[0, 2], multipliers=[1]),
        kf.RadialBasis(np.arange(6.0).reshape(2, 3), kind="gaussian", epsilon=0.5),
        kf.Concat(kf.Polynomial(2), kf.RadialBasis(np.zeros((1, 3)))),
    ],
)
def test_core_dictionary_pickles_and_fingerprints_through_its_spec(d):
    import pickle

    built = d.build(3)
    kind, params = built.spec
    again = pickle.loads(pickle.dumps(built))
    rebuilt = kf._core.DictionaryCore.from_spec(kind, params)
    assert again.fingerprint == rebuilt.fingerprint == built.fingerprint
    assert again.spec[0] == kind and again.n_features == built.n_features
    z = np.random.default_rng(5).normal(size=(4, 3))
    np.testing.assert_array_equal(again.evaluate(z).values, built.evaluate(z).values)


def test_fingerprints_tell_dictionaries_apart():
    fps = {
        kf.Polynomial(2).build(3).fingerprint,
        kf.Polynomial(3).build(3).fingerprint,
        kf.Polynomial(2).build(2).fingerprint,
        kf.Trigonometric([0]).build(3).fingerprint,
        kf.Trigonometric([1]).build(3).fingerprint,
        kf.RadialBasis(np.zeros((1, 3)), kind="gaussian", epsilon=1.0).build(3).fingerprint,
        kf.RadialBasis(np.zeros((1, 3)), kind="gaussian", epsilon=2.0).build(3).fingerprint,
        kf.RadialBasis(np.zeros((1, 3))).build(3).fingerprint,
    }
    assert len(fps) == 8


@pytest.mark.parametrize(
    ("kind", "params", "match"),
    [
        ("polynomial", {"nz": 2, "degree": 0}, "degree must be >= 1"),
        ("polynomial", {"nz": 2}, "needs the parameter degree"),
        ("polynomial", {"nz": 2, "degree": 2, "order": 1}, 'no parameter "order"'),
        ("trigonometric", {"nz": 2, "angles": [0, 0], "multipliers": []}, "angles contains 0"),
        ("radial_basis", {"centers": np.zeros((1, 2)), "kind": "cubic", "epsilon": 1.0}, "kind"),
        ("concat", {"parts": []}, "at least one dictionary"),
        ("spline", {}, "unknown dictionary kind"),
    ],
)
def test_core_dictionary_spec_errors_name_the_argument(kind, params, match):
    with pytest.raises(kf.KoopfastError, match=match):
        kf._core.DictionaryCore.from_spec(kind, params)
