"""The Koopman refinement layer and the hierarchical controller (koopfast.robot)."""

from __future__ import annotations

import koopfast as kf
import koopfast.robot as R
import numpy as np
import pytest
from koopfast.robot import KoopmanController, NominalController, track
from koopfast.systems.rosbot import Rosbot, RosbotParams, collect_rosbot

UNICYCLE = kf.Trigonometric(angles=[2], multipliers=[3, 4])


@pytest.fixture(scope="module")
def data():
    return collect_rosbot(4, 300, rng=3, params=RosbotParams.ideal())


@pytest.fixture(scope="module")
def model(data):
    return kf.EDMDc(UNICYCLE).fit(*data)


def test_closed_loop_tracks_the_semicircle_on_the_ideal_plant():
    ideal = RosbotParams.ideal()
    X, U = collect_rosbot(6, 500, rng=11, params=ideal)
    model = kf.EDMDc(UNICYCLE).fit(X, U)
    ref = R.semicircle(20.0)
    for horizon in (1, 3):
        ctrl = KoopmanController(model, horizon=horizon)
        tr = track(Rosbot(ideal), ctrl, ref, pose0=(0.05, -0.05, 0.1))
        err = np.linalg.norm(tr.poses[:, :2] - ref.xy, axis=1)
        assert tr.commands.shape == (len(ref) - 1, 2) and tr.targets.shape == (len(ref) - 1, 3)
        assert np.all(np.isfinite(tr.poses))
        assert err[-10:].max() < 0.005 < err[0]  # converged onto the reference
        assert tr.mse().sum() < 1e-3
        # the target is the reference H holds ahead
        np.testing.assert_allclose(tr.targets[10, :2], ref.xy[10 + horizon])
        # The nominal law alone also tracks; the refinement is not worse on the ideal plant.
        base = track(Rosbot(ideal), NominalController(), ref, pose0=(0.05, -0.05, 0.1))
        assert tr.mse().sum() <= 1.5 * base.mse().sum()


def test_track_takes_any_reference(model):
    """A Reference, a time-stamped pose sequence and a callable give the same closed loop."""
    ref = R.figure_eight(20.0, size=0.8)
    a, w = 0.8, 2 * np.pi / 20.0

    def f(t):
        return np.column_stack([a * np.sin(w * t), 0.5 * a * np.sin(2 * w * t)])

    plant = Rosbot(RosbotParams.ideal())
    runs = [
        track(plant, KoopmanController(model), r, duration=20.0)
        for r in (ref, (ref.t, ref.poses, ref.commands), f)
    ]
    np.testing.assert_array_equal(runs[0].poses, runs[1].poses)
    # the callable's finite-difference feedforward differs from the analytic one by ~1e-7
    np.testing.assert_allclose(runs[0].poses, runs[2].poses, atol=1e-5)
    np.testing.assert_allclose(runs[0].poses[0], ref.start_pose)  # starts on the reference
    assert runs[0].mse().sum() < 1e-3


def test_corrections_use_the_estimated_error(data, model):
    X, U = data
    noise = kf.paper_uniform(0.5, [1.0, 2.0, 0.0])
    noisy = kf.EDMDc(UNICYCLE).fit(kf.add_noise(X, noise, rng=0), U)
    sens = kf.NoiseSensitivity(noisy, noise, estimator="second_order", n_samples=0)
    with pytest.raises(kf.KoopfastError, match="needs the correction's band"):
        KoopmanController(noisy, sens)  # n_samples=0: no band for the trust layer
    # The exact correction equals refining on the model with K - dK, for every horizon.
    x, u_o = np.array([0.2, 0.4, 0.3]), np.array([0.3, 0.2])
    for horizon in (1, 3):
        corrected = KoopmanController(noisy, sens, horizon=horizon, trust=None)
        clean_est = KoopmanController(sens.corrected_model(), horizon=horizon)
        t = np.array([0.2 + 0.03 * horizon, 0.4 + 0.01 * horizon, 0.32])
        np.testing.assert_allclose(
            corrected.refine(x, u_o, t), clean_est.refine(x, u_o, t), atol=1e-9
        )
    # The online estimator shifts the one-step target by the error estimated at (x, u_o).
    plain = KoopmanController(noisy, horizon=1)
    online = KoopmanController(noisy, sens.online(outputs="all"), horizon=1)
    err = sens.prediction_error(x, u_o)
    np.testing.assert_allclose(online.refine(x, u_o, t), plain.refine(x, u_o, t + err), atol=1e-12)
    with pytest.raises(kf.KoopfastError):
        KoopmanController(noisy, sens.online(), horizon=3)
    with pytest.raises(TypeError):
        KoopmanController(noisy, correction="yes")
    with pytest.raises(kf.KoopfastError):
        KoopmanController(noisy, horizon=0)
    with pytest.raises(kf.KoopfastError):
        KoopmanController(noisy, horizon=-1)
    with pytest.raises(kf.ShapeError):
        KoopmanController(noisy, weights=(1, 1, 0, 0))
