"""The Koopman refinement layer and the hierarchical controller (koopfast.robot)."""

from __future__ import annotations

import koopfast as kf
import numpy as np
import pytest
from koopfast.robot import KoopmanController, NominalController, semicircle_reference, track
from koopfast.systems.rosbot import Rosbot, RosbotParams, collect_rosbot

UNICYCLE = kf.Trigonometric(angles=[2], multipliers=[3, 4])


@pytest.fixture(scope="module")
def data():
    return collect_rosbot(4, 300, rng=3, params=RosbotParams.ideal())


@pytest.fixture(scope="module")
def model(data):
    return kf.EDMDc(UNICYCLE).fit(*data)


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
    sens = kf.NoiseSensitivity(noisy, noise, order=2, n_samples=0)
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
