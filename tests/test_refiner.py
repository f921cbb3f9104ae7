"""The multi-hold Koopman layer through the binding (``koopfast._core.KoopmanRefiner``), checked
against a numpy rollout of the fitted model, a brute-force grid over inputs and finite
differences."""

from __future__ import annotations

import threading

import koopfast as kf
import numpy as np
import pytest
from koopfast import _core
from koopfast.systems.rosbot import RosbotParams, collect_rosbot

UNICYCLE = kf.Trigonometric(angles=[2], multipliers=[3, 4])
BOUNDS = np.array([[-1.0, 1.0], [-3.0, 3.0]])


@pytest.fixture(scope="module")
def data():
    return collect_rosbot(4, 300, rng=3, params=RosbotParams())


@pytest.fixture(scope="module")
def model(data):
    return kf.EDMDc(UNICYCLE).fit(*data)


def _refiner(model, weights, rho, horizon=1, bounds=BOUNDS, iters=50):
    f = np.ascontiguousarray(model.koopman_operator_[:, model.selection_[: model.nx_]])
    return _core.KoopmanRefiner(
        model.dictionary_,
        f,
        model.nx_,
        np.asarray(weights, float),
        np.asarray(rho, float),
        np.ascontiguousarray(bounds, float),
        horizon,
        iters,
    )


def _rollout(model, x, U, horizon):
    """``x^(H)`` for a batch of inputs U (n, 2) held for ``horizon`` holds: repeated numpy
    one-step predictions of the fitted model (``EDMDc.predict``)."""
    X = np.tile(x, (len(U), 1))
    for _ in range(horizon):
        X = model.predict(X, U)
    return X


def _cost(model, x, U, target, weights, rho, u_o, horizon):
    pred = _rollout(model, x, U, horizon)
    return ((pred - target) ** 2 @ np.asarray(weights)) + ((U - u_o) ** 2 @ np.asarray(rho))


@pytest.mark.parametrize("horizon", [1, 3, 5])
def test_rollout_and_its_jacobian(model, horizon):
    r = _refiner(model, [1.0, 1.0, 0.0], [0.0, 0.0], horizon)
    x, u = np.array([0.3, -0.2, 0.7]), np.array([0.4, -0.9])
    np.testing.assert_allclose(r.rollout(x, u), _rollout(model, x, u[None], horizon)[0], 1e-12)
    xh, jac = r.rollout_jacobian(x, u)
    np.testing.assert_array_equal(xh, r.rollout(x, u))
    e = 1e-6
    fd = np.column_stack(
        [
            (
                _rollout(model, x, (u + e * d)[None], horizon)
                - _rollout(model, x, (u - e * d)[None], horizon)
            )[0]
            / (2 * e)
            for d in np.eye(2)
        ]
    )
    np.testing.assert_allclose(jac, fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("horizon", [1, 3])
@pytest.mark.parametrize("u_star", [(0.4, 0.9), (-0.6, -2.1), (0.95, 0.05)])
def test_meets_a_reachable_target_exactly_without_regularization(model, u_star, horizon):
    x = np.array([0.3, -0.2, 0.7])
    target = _rollout(model, x, np.array([u_star]), horizon)[0]  # independent numpy prediction
    r = _refiner(model, [1.0, 1.0, 0.0], [0.0, 0.0], horizon)
    u = r.refine(x, np.array([0.1, 0.0]), target)
    np.testing.assert_allclose(u, u_star, atol=1e-8)
    assert r.last_cost < 1e-20


@pytest.mark.parametrize("horizon", [1, 3])
@pytest.mark.parametrize("dictionary", [UNICYCLE, kf.Concat(kf.Polynomial(2), UNICYCLE)])
@pytest.mark.parametrize("case", range(3))
def test_matches_a_brute_force_grid_with_regularization(data, dictionary, case, horizon):
    m = kf.EDMDc(dictionary).fit(*data)
    rng = np.random.default_rng(case)
    x = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3)])
    u_o = np.array([rng.uniform(0, 0.8), rng.uniform(-1, 1)])
    # Targets: near the nominal rollout, or far enough to push v onto a bound.
    step = [0.05, 0.05, 0.1] if case < 2 else [0.3, 0.3, 0.4]
    target = _rollout(m, x, u_o[None], horizon)[0] + horizon * np.array(step) * rng.choice(
        [-1, 1], 3
    )
    weights, rho = [1.0, 1.0, 0.05], [0.01, 0.002]
    lo_hi = np.array([[-0.2, 0.8], [-1.5, 1.5]])
    r = _refiner(m, weights, rho, horizon, bounds=lo_hi)
    u = r.refine(x, u_o, target)
    assert np.all(u >= lo_hi[:, 0]) and np.all(u <= lo_hi[:, 1])
    vs = np.linspace(*lo_hi[0], 301)
    ws = np.linspace(*lo_hi[1], 301)
    V, Wg = np.meshgrid(vs, ws, indexing="ij")
    grid = np.column_stack([V.ravel(), Wg.ravel()])
    costs = _cost(m, x, grid, target, weights, rho, u_o, horizon)
    best = grid[np.argmin(costs)]
    c_hat = _cost(m, x, u[None], target, weights, rho, u_o, horizon)[0]
    assert c_hat <= costs.min() + 1e-12
    np.testing.assert_allclose(r.last_cost, c_hat, rtol=1e-10)
    assert np.all(np.abs(u - best) <= 2 * np.array([vs[1] - vs[0], ws[1] - ws[0]])), (u, best)


def test_one_refiner_shared_by_threads(model):
    """8 threads on one refiner: no 'Already borrowed', results equal to single-threaded ones."""
    r = _refiner(model, [1.0, 1.0, 0.0], [0.01, 0.01], horizon=3)
    rng = np.random.default_rng(0)
    cases = [
        (rng.uniform(-1, 1, 3), rng.uniform([0, -1], [0.8, 1]), rng.uniform(-1, 1, 3))
        for _ in range(40)
    ]
    want = [r.refine(x, uo, t) for x, uo, t in cases]
    got: dict[int, list] = {}
    errors: list[BaseException] = []

    def work(i):
        try:
            got[i] = [r.refine(x, uo, t) for _ in range(20) for x, uo, t in cases][-len(cases) :]
        except BaseException as e:  # pragma: no cover - reported below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(i,)) for i in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    for i in range(8):
        for a, b in zip(got[i], want, strict=True):
            np.testing.assert_array_equal(a, b)


def test_refiner_validates_its_inputs(model):
    r = _refiner(model, [1.0, 1.0, 0.1], [0.01, 0.01], horizon=3)
    x, u, t = np.zeros(3), np.zeros(2), np.zeros(3)
    assert (r.nx, r.nu, r.horizon) == (3, 2, 3)
    with pytest.raises(kf.NonFiniteError):
        r.refine(np.array([0.0, np.nan, 0.0]), u, t)
    with pytest.raises(kf.NonFiniteError):
        r.refine(x, u, np.array([0.0, 0.0, np.inf]))
    with pytest.raises(kf.ShapeError):
        r.refine(x, u, np.zeros(2))
    with pytest.raises(kf.ShapeError):
        r.refine(np.zeros(4), u, t)
    with pytest.raises(kf.ShapeError):
        r.refine(x, np.zeros(3), t)
    with pytest.raises(kf.ShapeError):
        r.rollout(x, np.zeros(3))
    with pytest.raises(kf.KoopfastError):
        _refiner(model, [1.0, 1.0, -1.0], [0.01, 0.01])
    with pytest.raises(kf.KoopfastError):
        _refiner(model, [1.0, 1.0, 1.0], [0.01, 0.01], horizon=0)
    with pytest.raises(kf.KoopfastError):
        _refiner(model, [1.0, 1.0, 1.0], [0.01, 0.01], bounds=[[1.0, -1.0], [-3.0, 3.0]])
    with pytest.raises(kf.ShapeError):
        _refiner(model, [1.0, 1.0], [0.01, 0.01])
    with pytest.raises(kf.ShapeError):
        _refiner(model, [1.0, 1.0, 1.0], [0.01, 0.01], bounds=np.zeros((2, 3)))
    with pytest.raises(kf.ShapeError):  # F must hold every state column
        _core.KoopmanRefiner(
            model.dictionary_,
            np.zeros((model.n_features_, 2)),
            3,
            np.ones(3),
            np.ones(2),
            BOUNDS,
        )
