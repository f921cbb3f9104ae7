"""Reference paths (koopfast.robot.reference): the built-ins' poses, headings and feedforward
against finite differences of their own positions, and the pose-sequence and callable
constructors against the analytic built-ins."""

from __future__ import annotations

import math

import koopfast as kf
import numpy as np
import pytest
from koopfast.robot import reference as R
from koopfast.systems.rosbot import Rosbot, RosbotParams

FINE = 1e-3  # fine sampling for the finite-difference checks [s]

BUILTINS = {
    "semicircle": lambda dt: R.semicircle(20.0, dt=dt),
    "figure_eight": lambda dt: R.figure_eight(30.0, size=1.0, dt=dt),
    "line_with_turn": lambda dt: R.line_with_turn(dt=dt),
    "line_with_right_turn": lambda dt: R.line_with_turn(angle=-2.0, radius=0.4, dt=dt),
}


@pytest.mark.parametrize("name", BUILTINS)
def test_heading_is_the_continuous_direction_of_motion(name):
    ref = BUILTINS[name](FINE)
    d = np.diff(ref.xy, axis=0)
    mid = 0.5 * (ref.theta[1:] + ref.theta[:-1])
    # The chord direction equals the tangent at the midpoint to O(dt^2) on smooth pieces; on
    # the line-turn junctions the heading moves by at most omega * dt there.
    tol = 1e-6 if "line" not in name else np.abs(ref.omega).max() * FINE
    np.testing.assert_allclose(np.arctan2(d[:, 1], d[:, 0]), kf.systems.wrap_angle(mid), atol=tol)
    # continuous (never wrapped): steps bounded by the yaw rate
    assert np.abs(np.diff(ref.theta)).max() <= np.abs(ref.omega).max() * FINE * (1 + 1e-6)


@pytest.mark.parametrize("name", BUILTINS)
def test_feedforward_matches_finite_differences(name):
    ref = BUILTINS[name](FINE)
    speed = np.linalg.norm(np.diff(ref.xy, axis=0), axis=1) / FINE
    v_mid = 0.5 * (ref.v[1:] + ref.v[:-1])
    np.testing.assert_allclose(speed, v_mid, rtol=1e-5, atol=1e-6)
    yaw = np.diff(ref.theta) / FINE
    w_mid = 0.5 * (ref.omega[1:] + ref.omega[:-1])
    if "line" in name:  # omega steps at the junctions: compare away from them
        ok = np.diff(ref.omega) == 0
        np.testing.assert_allclose(yaw[ok], w_mid[ok], atol=1e-9)
    else:
        np.testing.assert_allclose(yaw, w_mid, rtol=1e-5, atol=1e-6)
    assert np.all(ref.v > 0)


def test_semicircle_geometry_and_exact_feedforward():
    T = 20.0
    ref = R.semicircle(T, dt=0.1)
    assert len(ref) == 101 and ref.xy.shape == (101, 2) and ref.poses.shape == (101, 3)
    assert ref.dt == pytest.approx(0.1) and ref.name == "semicircle"
    np.testing.assert_allclose(ref.t[-1], T / 2)
    np.testing.assert_allclose(ref.xy[0], [0, 0], atol=1e-15)
    np.testing.assert_allclose(ref.xy[-1], [0, 2], atol=1e-12)
    np.testing.assert_allclose(np.hypot(ref.xy[:, 0], ref.xy[:, 1] - 1), 1, atol=1e-12)
    np.testing.assert_allclose(ref.v, 2 * np.pi / T)
    np.testing.assert_allclose(ref.omega, 2 * np.pi / T)
    # the feedforward alone drives the ideal unicycle exactly along the reference
    P = Rosbot(RosbotParams.ideal()).simulate(ref.poses[0], ref.commands[:-1])
    np.testing.assert_allclose(P, ref.poses, atol=1e-12)


def test_figure_eight_crosses_itself_and_closes():
    ref = R.figure_eight(30.0, size=1.5, dt=0.1)
    assert len(ref) == 301
    np.testing.assert_allclose(ref.xy[0], [0, 0], atol=1e-15)
    np.testing.assert_allclose(ref.xy[150], [0, 0], atol=1e-12)  # the crossing at T/2
    np.testing.assert_allclose(ref.xy[-1], [0, 0], atol=1e-12)
    assert ref.theta[0] == pytest.approx(math.pi / 4)
    # the two passes through the origin cross at right angles (+pi/4, then -pi/4 mod pi)
    assert kf.systems.wrap_angle(ref.theta[150] - ref.theta[0]) == pytest.approx(
        -math.pi / 2, abs=1e-12
    ) or kf.systems.wrap_angle(ref.theta[150] - ref.theta[0]) == pytest.approx(
        math.pi / 2, abs=1e-12
    )
    assert np.abs(ref.xy[:, 0]).max() == pytest.approx(1.5, rel=1e-3)
    # the feedforward drives the ideal unicycle close to the path (varying speeds, held 0.1 s)
    P = Rosbot(RosbotParams.ideal()).simulate(ref.poses[0], ref.commands[:-1])
    assert np.linalg.norm(P[:, :2] - ref.xy, axis=1).max() < 0.05


def test_line_with_turn_pieces():
    ref = R.line_with_turn(speed=0.25, first=1.0, radius=0.5, angle=math.pi / 2, second=0.5)
    line1 = ref.xy[:, 0] <= 1.0 + 1e-12
    np.testing.assert_allclose(ref.xy[line1, 1], 0.0, atol=1e-15)
    np.testing.assert_allclose(ref.theta[line1], 0.0)
    assert ref.theta[-1] == pytest.approx(math.pi / 2)
    np.testing.assert_allclose(ref.xy[-1], [1.5, 0.5 + 0.5], atol=0.25 * 0.1 + 1e-12)
    on_arc = ref.omega != 0
    np.testing.assert_allclose(np.hypot(ref.xy[on_arc, 0] - 1.0, ref.xy[on_arc, 1] - 0.5), 0.5)
    np.testing.assert_allclose(ref.omega[on_arc], 0.5)
    assert ref.duration == pytest.approx(math.floor((1.5 + 0.25 * math.pi) / 0.25 / 0.1) * 0.1)


@pytest.mark.parametrize("with_heading", [False, True])
def test_from_function_matches_the_analytic_semicircle(with_heading):
    T = 20.0
    w = 2 * np.pi / T
    if with_heading:

        def f(t):
            return np.column_stack([np.sin(w * t), 1 - np.cos(w * t), w * t])

    else:

        def f(t):
            return np.column_stack([np.sin(w * t), 1 - np.cos(w * t)])

    got = R.as_reference(f, dt=0.1, duration=T / 2)
    want = R.semicircle(T, dt=0.1)
    np.testing.assert_allclose(got.t, want.t)
    np.testing.assert_allclose(got.xy, want.xy, atol=1e-15)
    np.testing.assert_allclose(got.theta, want.theta, atol=1e-9)
    np.testing.assert_allclose(got.v, want.v, rtol=1e-6)
    np.testing.assert_allclose(got.omega, want.omega, rtol=1e-4)
    # given velocities are used as they are
    given = R.Reference.from_function(
        f, T / 2, 0.1, velocities=lambda t: np.column_stack([np.full_like(t, 7.0), 0 * t])
    )
    np.testing.assert_array_equal(given.v, 7.0)


def test_from_poses_resamples_irregular_stamps_onto_the_grid():
    ref = R.figure_eight(30.0, dt=0.1)
    rng = np.random.default_rng(0)
    t = np.sort(np.concatenate([[0.0, 30.0], rng.uniform(0, 30, 6000)]))
    a, w = 1.0, 2 * np.pi / 30.0
    xy = np.column_stack([a * np.sin(w * t), 0.5 * a * np.sin(2 * w * t)])
    got = R.as_reference((t, xy), dt=0.1)
    np.testing.assert_allclose(got.t, ref.t, atol=1e-12)
    np.testing.assert_allclose(got.xy, ref.xy, atol=1e-4)
    np.testing.assert_allclose(got.theta, ref.theta, atol=2e-3)
    np.testing.assert_allclose(got.v, ref.v, atol=2e-3)
    np.testing.assert_allclose(got.omega, ref.omega, atol=2e-2)
    # poses on the grid with velocities are taken as given
    same = R.as_reference((ref.t, ref.poses, ref.commands), dt=0.1)
    np.testing.assert_array_equal(same.xy, ref.xy)
    np.testing.assert_array_equal(same.omega, ref.omega)


def test_a_stop_keeps_the_heading():
    t = np.arange(0, 3.01, 0.1)
    x = np.minimum(t, 1.0)  # moves along x, then stops
    xy = np.column_stack([x, x])
    ref = R.Reference.from_poses(t, xy)
    np.testing.assert_allclose(ref.theta, math.pi / 4)
    assert ref.v[-1] == pytest.approx(0, abs=1e-12)


def test_bad_references_are_refused():
    ref = R.semicircle(20.0)
    with pytest.raises(kf.KoopfastError):
        R.as_reference(ref, dt=0.05)
    with pytest.raises(kf.KoopfastError):
        R.as_reference(lambda t: np.zeros((len(t), 2)), dt=0.1)
    with pytest.raises(kf.KoopfastError):  # never moves
        R.as_reference(lambda t: np.zeros((len(t), 2)), dt=0.1, duration=1.0)
    with pytest.raises(kf.ShapeError):
        R.as_reference(lambda t: np.zeros(len(t)), dt=0.1, duration=1.0)
    with pytest.raises(TypeError):
        R.as_reference("semicircle")
    with pytest.raises(kf.KoopfastError):
        R.as_reference((np.array([0.0, 0.2, 0.1]), np.zeros((3, 2))))
    with pytest.raises(kf.ShapeError):
        R.as_reference((np.arange(4.0), np.zeros((3, 2))))
    with pytest.raises(kf.NonFiniteError):
        R.Reference(np.arange(3.0), np.full((3, 2), np.nan), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(kf.KoopfastError):
        R.Reference(np.array([0, 1, 3.0]), np.zeros((3, 2)), np.zeros(3), np.zeros(3), np.zeros(3))
    with pytest.raises(kf.KoopfastError):
        R.line_with_turn(angle=0.0)
    assert set(R.BUILTIN) == {"semicircle", "figure_eight", "line_with_turn"}
    assert all(len(b(dt=0.1)) > 10 for b in R.BUILTIN.values())
    # the arrays are read-only: a reference cannot be edited behind a controller's back
    with pytest.raises(ValueError):
        ref.xy[0, 0] = 1.0


def test_pose_ahead_continues_along_the_last_arc():
    ref = R.semicircle(20.0, dt=0.1)  # a constant arc: its continuation is the same circle
    n = len(ref)
    np.testing.assert_array_equal(ref.pose_ahead(3, 4), ref.poses[7])
    w = 2 * np.pi / 20.0
    for extra in (1, 3):
        t = ref.t[-1] + extra * 0.1
        np.testing.assert_allclose(
            ref.pose_ahead(n - 1, extra), [np.sin(w * t), 1 - np.cos(w * t), w * t], atol=1e-12
        )
    line = R.line_with_turn(second=0.5)
    p = line.pose_ahead(len(line) - 2, 5)
    np.testing.assert_allclose(p[2], line.theta[-1])
    np.testing.assert_allclose(np.linalg.norm(p[:2] - line.xy[-1]), 4 * 0.1 * line.v[-1])
