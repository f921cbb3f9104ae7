"""The Koopman refinement layer and the hierarchical controller (koopfast.control)."""

from __future__ import annotations

import koopfast as kf
import numpy as np
import pytest
from koopfast import _core
from koopfast.control import KoopmanController, NominalController, track
from koopfast.systems.rosbot import Rosbot, RosbotParams, collect_rosbot, semicircle_reference

UNICYCLE = kf.Trigonometric(angles=[2], multipliers=[3, 4])
BOUNDS = np.array([[-1.0, 1.0], [-3.0, 3.0]])


@pytest.fixture(scope="module")
def data():
    return collect_rosbot(4, 300, rng=3, params=RosbotParams.ideal())


@pytest.fixture(scope="module")
def model(data):
    return kf.EDMDc(UNICYCLE).fit(*data)


def _refiner(model, n_out, weights, rho, bounds=BOUNDS, iters=50):
    f = np.ascontiguousarray(model.koopman_operator_[:, model.selection_[:n_out]])
    return _core.KoopmanRefiner(
        model.dictionary_,
        f,
        model.nx_,
        np.asarray(weights, float),
        np.asarray(rho, float),
        np.ascontiguousarray(bounds, float),
        iters,
    )


def _cost(model, x, U, target, weights, rho, u_o):
    """The refinement cost on a batch of inputs U (n, 2), computed in numpy."""
    n_out = len(target)
    pred = model.predict(np.tile(x, (len(U), 1)), U)[:, :n_out]
    return ((pred - target) ** 2 @ np.asarray(weights)) + ((U - u_o) ** 2 @ np.asarray(rho))


@pytest.mark.parametrize("u_star", [(0.4, 0.9), (-0.6, -2.1), (0.95, 0.05), (0.2, 2.9)])
def test_meets_a_reachable_target_exactly_without_regularization(model, u_star):
    x = np.array([0.3, -0.2, 0.7])
    target = model.predict(x, np.array(u_star))[:2]  # independent numpy prediction
    r = _refiner(model, 2, [1.0, 1.0], [0.0, 0.0])
    u = r.refine(x, np.array([0.1, 0.0]), target)
    np.testing.assert_allclose(u, u_star, atol=1e-8)
    np.testing.assert_allclose(r.predict(x, np.array(u_star)), target, rtol=1e-12, atol=1e-14)
    assert r.last_cost < 1e-20


@pytest.mark.parametrize("dictionary", [UNICYCLE, kf.Concat(kf.Polynomial(2), UNICYCLE)])
@pytest.mark.parametrize("case", range(3))
def test_matches_a_brute_force_grid_with_regularization(data, dictionary, case):
    m = kf.EDMDc(dictionary).fit(*data)
    rng = np.random.default_rng(case)
    x = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(-3, 3)])
    u_o = np.array([rng.uniform(0, 0.8), rng.uniform(-1, 1)])
    # Targets: one reachable-ish, one pushing v onto its upper bound.
    step = [0.05, 0.05, 0.1] if case < 2 else [0.3, 0.3, 0.4]
    target = m.predict(x, u_o) + np.array(step) * rng.choice([-1, 1], 3)
    weights, rho = [1.0, 1.0, 0.05], [0.01, 0.002]
    lo_hi = np.array([[-0.2, 0.8], [-1.5, 1.5]])
    r = _refiner(m, 3, weights, rho, bounds=lo_hi)
    u = r.refine(x, u_o, target)
    assert np.all(u >= lo_hi[:, 0]) and np.all(u <= lo_hi[:, 1])
    vs = np.linspace(*lo_hi[0], 401)
    ws = np.linspace(*lo_hi[1], 401)
    V, Wg = np.meshgrid(vs, ws, indexing="ij")
    grid = np.column_stack([V.ravel(), Wg.ravel()])
    costs = _cost(m, x, grid, target, weights, rho, u_o)
    best = grid[np.argmin(costs)]
    c_hat = _cost(m, x, u[None], target, weights, rho, u_o)[0]
    assert c_hat <= costs.min() + 1e-12
    np.testing.assert_allclose(r.last_cost, c_hat, rtol=1e-10)
    assert np.all(np.abs(u - best) <= 2 * np.array([vs[1] - vs[0], ws[1] - ws[0]])), (u, best)


def test_refiner_validates_its_inputs(model):
    r = _refiner(model, 3, [1.0, 1.0, 0.1], [0.01, 0.01])
    x, u, t = np.zeros(3), np.zeros(2), np.zeros(3)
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
    with pytest.raises(kf.KoopfastError):
        _refiner(model, 3, [1.0, 1.0, -1.0], [0.01, 0.01])
    with pytest.raises(kf.KoopfastError):
        _refiner(model, 3, [1.0, 1.0, 1.0], [0.01, 0.01], bounds=[[1.0, -1.0], [-3.0, 3.0]])
    with pytest.raises(kf.ShapeError):
        _refiner(model, 3, [1.0, 1.0], [0.01, 0.01])
    with pytest.raises(kf.ShapeError):
        _refiner(model, 3, [1.0, 1.0, 1.0], [0.01, 0.01], bounds=np.zeros((2, 3)))


def test_closed_loop_tracks_the_semicircle_on_the_ideal_plant(data):
    ideal = RosbotParams.ideal()
    X, U = collect_rosbot(6, 500, rng=11, params=ideal)
    model = kf.EDMDc(UNICYCLE).fit(X, U)
    ref = semicircle_reference(20.0)
    ctrl = KoopmanController(model)
    tr = track(Rosbot(ideal), ctrl, ref, pose0=(0.05, -0.05, 0.1))
    err = np.linalg.norm(tr.poses[:, :2] - ref.xy, axis=1)
    assert tr.commands.shape == (len(ref) - 1, 2) and tr.targets.shape == (len(ref) - 1, 3)
    assert np.all(np.isfinite(tr.poses))
    assert err[-10:].max() < 0.005 < err[0]  # converged onto the reference
    assert tr.mse().sum() < 1e-3
    # The nominal law alone also tracks; the refinement is not worse on the ideal plant.
    base = track(Rosbot(ideal), NominalController(), ref, pose0=(0.05, -0.05, 0.1))
    assert tr.mse().sum() <= 1.5 * base.mse().sum()


def test_corrections_use_the_estimated_error(data, model):
    X, U = data
    noise = kf.paper_uniform(0.5, [1.0, 2.0, 0.0])
    noisy = kf.EDMDc(UNICYCLE).fit(kf.add_noise(X, noise, rng=0), U)
    sens = kf.NoiseSensitivity(noisy, noise, estimator="second_order", n_samples=0)
    plain = KoopmanController(noisy)
    corrected = KoopmanController(noisy, sens)
    sel = noisy.selection_[:3]
    np.testing.assert_allclose(
        corrected.F_, noisy.koopman_operator_[:, sel] - sens.delta_koopman_[:, sel]
    )
    # The exact correction equals refining on the model with K - dK.
    clean_est = KoopmanController(sens.corrected_model())
    x, u_o, t = np.array([0.2, 0.4, 0.3]), np.array([0.3, 0.2]), np.array([0.23, 0.41, 0.32])
    np.testing.assert_allclose(corrected.refine(x, u_o, t), clean_est.refine(x, u_o, t), atol=1e-9)
    # The online estimator shifts the target by the error estimated at (x, u_o).
    online = KoopmanController(noisy, sens.online(outputs="all"))
    err = sens.prediction_error(x, u_o)
    np.testing.assert_allclose(online.refine(x, u_o, t), plain.refine(x, u_o, t + err), atol=1e-12)
    with pytest.raises(TypeError):
        KoopmanController(noisy, correction="yes")
