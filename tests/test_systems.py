"""Tests of koopfast.systems: Van der Pol RK4 plant and the simulated ROSbot."""

from __future__ import annotations

import importlib
import math

import numpy as np
import pytest

S = importlib.import_module("koopfast.systems")
VanderPol = S.VanderPol
RosbotParams = S.RosbotParams
Rosbot = S.Rosbot


# ----------------------------------------------------------------------------- Van der Pol


def test_vdp_vector_field_formula_and_batching():
    sys_ = VanderPol()
    rng = np.random.default_rng(0)
    x = rng.normal(size=(4, 3, 2))
    u = rng.normal(size=(4, 3, 1))
    f = sys_.f(x, u)
    assert f.shape == (4, 3, 2)
    x1, x2 = x[..., 0], x[..., 1]
    np.testing.assert_allclose(f[..., 0], 2 * x2)
    np.testing.assert_allclose(f[..., 1], -0.8 * x1 + 2 * x2 - 10 * x1**2 * x2 + u[..., 0])
    # single state, broadcast input
    np.testing.assert_allclose(sys_.f([1.0, 2.0], [0.5]), [4.0, -0.8 + 4.0 - 20.0 + 0.5])
    np.testing.assert_allclose(sys_.f(x, np.array([0.3])), sys_.f(x, np.full((4, 3, 1), 0.3)))


class _Linear(VanderPol):
    """Same integrator, linear vector field x' = A x + b u (exact solution known)."""

    A = np.array([[-0.3, 2.0], [-1.5, -0.4]])
    b = np.array([0.0, 1.0])

    def f(self, x, u):
        x = np.asarray(x, float)
        u = np.asarray(u, float)
        return x @ self.A.T + u * self.b


def _expm(M: np.ndarray) -> np.ndarray:
    # scaling and squaring with a long Taylor series (numpy only)
    s = 10
    Ms = M / 2**s
    E = np.eye(M.shape[0])
    term = np.eye(M.shape[0])
    for k in range(1, 25):
        term = term @ Ms / k
        E = E + term
    for _ in range(s):
        E = E @ E
    return E


def test_rk4_on_linear_system_is_fourth_order_taylor_and_close_to_exact():
    h = 0.05
    lin = _Linear(dt=h)
    A, b = lin.A, lin.b
    x0 = np.array([0.7, -0.2])
    u = np.array([0.4])
    I2 = np.eye(2)
    Ah = A * h
    taylor = I2 + Ah + Ah @ Ah / 2 + Ah @ Ah @ Ah / 6 + Ah @ Ah @ Ah @ Ah / 24
    gain = h * (I2 + Ah / 2 + Ah @ Ah / 6 + Ah @ Ah @ Ah / 24)
    expected = taylor @ x0 + gain @ b * u[0]
    np.testing.assert_allclose(lin.step(x0, u), expected, rtol=0, atol=1e-15)
    # and the exact ZOH solution differs only at O(h^5)
    aug = np.zeros((3, 3))
    aug[:2, :2] = A
    aug[:2, 2] = b
    E = _expm(aug * h)
    exact = E[:2, :2] @ x0 + E[:2, 2] * u[0]
    err = np.abs(lin.step(x0, u) - exact).max()
    assert err < 1e-7
    assert err > 0  # not the exact exponential: it is RK4


def test_rk4_convergence_order_against_fine_solution():
    x0 = np.array([0.8, -0.5])
    t_end, u = 1.0, 0.5

    def final(dt):
        n = int(round(t_end / dt))
        return VanderPol(dt=dt).simulate(x0, np.full((n, 1), u))[-1]

    ref = final(1e-4)
    errs = [np.linalg.norm(final(dt) - ref) for dt in (0.1, 0.05, 0.025)]
    ratios = [errs[0] / errs[1], errs[1] / errs[2]]
    for r in ratios:
        assert 12 < r < 20, (errs, ratios)


def test_simulate_matches_repeated_step_single_and_batch():
    sys_ = VanderPol(dt=0.01)
    rng = np.random.default_rng(1)
    U = rng.uniform(-1, 1, size=(50, 1))
    x0 = np.array([0.3, -0.9])
    X = sys_.simulate(x0, U)
    assert X.shape == (51, 2)
    x = x0
    for t in range(50):
        x = sys_.step(x, U[t])
        np.testing.assert_allclose(X[t + 1], x, rtol=1e-13, atol=1e-14)
    # batch path
    x0b = rng.uniform(-1, 1, size=(3, 2))
    Ub = rng.uniform(-1, 1, size=(20, 3, 1))
    Xb = sys_.simulate(x0b, Ub)
    assert Xb.shape == (21, 3, 2)
    for i in range(3):
        np.testing.assert_allclose(Xb[:, i], sys_.simulate(x0b[i], Ub[:, i]), atol=1e-13)
    # 1-D input accepted
    np.testing.assert_allclose(sys_.simulate(x0, U[:, 0]), X)


def test_vdp_validation():
    with pytest.raises(ValueError, match="dt"):
        VanderPol(dt=0.0)
    sys_ = VanderPol()
    with pytest.raises(ValueError, match=r"\(\.\.\., 2\)"):
        sys_.f(np.zeros(3), np.zeros(1))
    with pytest.raises(ValueError, match=r"\(T, 1\)"):
        sys_.simulate(np.zeros(2), np.zeros((5, 2)))


def test_collect_vanderpol_shapes_distribution_and_consistency():
    X, U = S.collect_vanderpol(5000, np.random.default_rng(3))
    assert X.shape == (5001, 2) and U.shape == (5001, 1)
    assert np.all(np.abs(X[0]) <= 1.0)
    assert U.min() >= -1 and U.max() <= 1
    assert abs(U.mean()) < 0.05 and abs(U.var() - 1 / 3) < 0.03
    # transitions are the RK4 plant with the stored inputs
    np.testing.assert_allclose(X[1:], VanderPol().step(X[:-1], U[:-1]), atol=1e-12)
    # bounded: attracted to the limit cycle
    assert np.abs(X[1000:]).max() < 1.5
    # reproducible with a seed, different for another seed
    X2, U2 = S.collect_vanderpol(5000, 3)
    np.testing.assert_array_equal(X, X2)
    np.testing.assert_array_equal(U, U2)
    X3, _ = S.collect_vanderpol(5000, 4)
    assert not np.allclose(X, X3)


def test_collect_vanderpol_options_and_bound():
    X, U = S.collect_vanderpol(100, 0, x0=[0.2, -0.1], u_range=(0.0, 0.5))
    np.testing.assert_array_equal(X[0], [0.2, -0.1])
    assert U.min() >= 0 and U.max() <= 0.5
    # from far outside, still bounded
    X, _ = S.collect_vanderpol(3000, 0, x0=[2.5, -2.5])
    assert np.abs(X[-500:]).max() < 1.5
    with pytest.raises(RuntimeError, match="bound"):
        S.collect_vanderpol(2000, 0, bound=0.5)
    with pytest.raises(ValueError):
        S.collect_vanderpol(0, 0)


# ----------------------------------------------------------------------------- ROSbot


def test_rosbot_default_params_match_method():
    p = RosbotParams()
    assert p.hold == 0.1 and p.rate == 100.0 and p.substeps == 10
    assert p.v_max == 1.0 and p.accel_limit == 1.5
    assert p.yaw_gain == pytest.approx(1 / 1.106)
    assert p.distance_gain == pytest.approx(1 / 1.042)
    ideal = RosbotParams.ideal()
    assert ideal.yaw_gain == 1 and ideal.distance_gain == 1
    assert math.isinf(ideal.v_max) and math.isinf(ideal.accel_limit)
    with pytest.raises(ValueError):
        RosbotParams(hold=0.105)
    with pytest.raises(ValueError):
        RosbotParams(v_max=-1.0)
    with pytest.raises(ValueError):
        RosbotParams(process_noise_std=-0.1)


def test_ideal_straight_line():
    bot = Rosbot(RosbotParams.ideal())
    pose0 = np.array([1.0, 2.0, 0.3])
    P = bot.simulate(pose0, np.tile([0.5, 0.0], (10, 1)))
    t = np.arange(11) * 0.1
    np.testing.assert_allclose(P[:, 0], 1.0 + 0.5 * t * np.cos(0.3), atol=1e-12)
    np.testing.assert_allclose(P[:, 1], 2.0 + 0.5 * t * np.sin(0.3), atol=1e-12)
    np.testing.assert_allclose(P[:, 2], 0.3, atol=1e-15)


def test_ideal_circle_and_unwrapped_theta():
    v, w = 0.6, 0.8
    R = v / w
    bot = Rosbot(RosbotParams.ideal())
    P = bot.simulate([0.0, 0.0, 0.0], np.tile([v, w], (100, 1)))
    t = np.arange(101) * 0.1
    np.testing.assert_allclose(P[:, 0], R * np.sin(w * t), atol=1e-12)
    np.testing.assert_allclose(P[:, 1], R * (1 - np.cos(w * t)), atol=1e-12)
    np.testing.assert_allclose(P[:, 2], w * t, atol=1e-12)  # 8 rad: not wrapped
    assert P[-1, 2] > 2 * np.pi
    np.testing.assert_allclose(np.hypot(P[:, 0], P[:, 1] - R), R, atol=1e-12)


def test_gains_scale_distance_and_yaw():
    g, d = 1 / 1.106, 1 / 1.042
    v, w = 0.5, 1.0
    bot = Rosbot(RosbotParams.ideal().with_(yaw_gain=g, distance_gain=d))
    P = bot.simulate([0.0, 0.0, 0.0], np.tile([v, w], (30, 1)))
    t = np.arange(31) * 0.1
    R = d * v / (g * w)
    np.testing.assert_allclose(P[:, 2], g * w * t, atol=1e-12)
    np.testing.assert_allclose(P[:, 0], R * np.sin(g * w * t), atol=1e-12)
    np.testing.assert_allclose(P[:, 1], R * (1 - np.cos(g * w * t)), atol=1e-12)


def test_acceleration_ramp_persists_across_holds():
    bot = Rosbot(RosbotParams.ideal().with_(accel_limit=1.5))
    bot.reset([0.0, 0.0, 0.0])
    p1 = bot.step([0.9, 0.0])
    # after one hold (10 substeps of 0.01 s) the actual speed is 0.15, not 0.9
    np.testing.assert_allclose(bot.velocity, [0.15, 0.0], atol=1e-12)
    k = np.arange(1, 11)
    np.testing.assert_allclose(p1[0], np.sum(0.015 * k) * 0.01, atol=1e-12)
    for _ in range(9):
        p = bot.step([0.9, 0.0])
    # the ramp reaches 0.9 after 60 substeps; distance after 1 s:
    k = np.arange(1, 101)
    expected = np.sum(np.minimum(0.015 * k, 0.9)) * 0.01
    np.testing.assert_allclose(p[0], expected, atol=1e-12)
    np.testing.assert_allclose(bot.velocity[0], 0.9)
    # deceleration ramps too
    bot.step([0.0, 0.0])
    np.testing.assert_allclose(bot.velocity[0], 0.75, atol=1e-12)
    # reset stops the robot
    bot.reset([0.0, 0.0, 0.0])
    np.testing.assert_allclose(bot.velocity, 0.0)


def test_default_plant_lags_and_undershoots_ideal():
    cmds = np.tile([0.8, 0.5], (40, 1))
    ideal = Rosbot(RosbotParams.ideal()).simulate([0, 0, 0], cmds)
    real = Rosbot().simulate([0, 0, 0], cmds)
    dist_ideal = np.sum(np.linalg.norm(np.diff(ideal[:, :2], axis=0), axis=1))
    dist_real = np.sum(np.linalg.norm(np.diff(real[:, :2], axis=0), axis=1))
    assert dist_real < dist_ideal / 1.042  # gain plus ramp
    np.testing.assert_allclose(real[-1, 2], 0.5 * 4.0 / 1.106, atol=1e-12)  # omega has no ramp


def test_speed_limits_saturate_commands():
    bot = Rosbot(RosbotParams.ideal().with_(v_max=1.0, omega_max=3.0))
    P = bot.simulate([0.0, 0.0, 0.0], np.tile([2.0, 5.0], (20, 1)))
    t = np.arange(21) * 0.1
    np.testing.assert_allclose(P[:, 2], 3.0 * t, atol=1e-12)
    np.testing.assert_allclose(np.hypot(P[:, 0], P[:, 1] - 1 / 3), 1 / 3, atol=1e-12)
    P = bot.simulate([0.0, 0.0, 0.0], np.tile([-2.0, 0.0], (10, 1)))
    np.testing.assert_allclose(P[-1], [-1.0, 0.0, 0.0], atol=1e-12)


def test_process_noise_statistics_and_seed():
    std = 0.01
    params = RosbotParams.ideal().with_(process_noise_std=(std, 0.0, 0.0))
    bot = Rosbot(params, rng=0)
    incs = []
    for _ in range(3000):
        bot.reset([0.0, 0.0, 0.0])
        incs.append(bot.step([0.0, 0.0]))
    incs = np.array(incs)
    np.testing.assert_allclose(incs[:, 1:], 0.0)
    # 10 independent substeps per hold
    assert incs[:, 0].std() == pytest.approx(std * np.sqrt(10), rel=0.06)
    a = Rosbot(params, rng=5).simulate([0, 0, 0], np.ones((5, 2)))
    b = Rosbot(params, rng=5).simulate([0, 0, 0], np.ones((5, 2)))
    c = Rosbot(params, rng=6).simulate([0, 0, 0], np.ones((5, 2)))
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_rosbot_validation():
    bot = Rosbot()
    with pytest.raises(ValueError, match="command"):
        bot.step([1.0])
    with pytest.raises(ValueError, match="pose"):
        bot.reset([0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match=r"\(T, 2\)"):
        bot.simulate([0, 0, 0], np.zeros((4, 3)))


def test_collect_rosbot_chattering():
    params = RosbotParams()
    Xs, Us = S.collect_rosbot(4, 60, np.random.default_rng(2), params=params)
    assert len(Xs) == len(Us) == 4
    for X, U in zip(Xs, Us, strict=True):
        assert X.shape == (61, 3) and U.shape == (61, 2)
        assert U[:, 0].min() >= 0 and U[:, 0].max() <= 0.8
        assert np.abs(U[:, 1]).max() <= 1.5
        # piecewise constant with segments of 1..5 holds
        change = np.flatnonzero(np.any(np.diff(U, axis=0) != 0, axis=1)) + 1
        bounds = np.concatenate([[0], change, [len(U)]])
        seg = np.diff(bounds)
        assert seg[:-1].max() <= 5 and len(seg) > 60 / 5
        # the plant with the stored inputs reproduces the poses
        np.testing.assert_allclose(Rosbot(params).simulate(X[0], U[:-1]), X, atol=1e-12)
        # continuous heading
        assert np.abs(np.diff(X[:, 2])).max() <= 1.5 / 1.106 * 0.1 + 1e-12
    # initial poses differ across trials
    assert not np.allclose(Xs[0][0], Xs[1][0])
    Xf, Uf = S.collect_rosbot(2, 10, 0, hold_steps=2, pose0=[1.0, 2.0, 0.0])
    np.testing.assert_array_equal(Xf[1][0], [1.0, 2.0, 0.0])
    assert np.all(Uf[0][0:10:2] == Uf[0][1:11:2])
