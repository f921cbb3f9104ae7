"""The Kanayama tracking law (koopfast.robot.tracking) on the ideal unicycle."""

from __future__ import annotations

import koopfast.robot as R
import numpy as np
import pytest
from koopfast.systems.rosbot import Rosbot, RosbotParams


def test_kanayama_zero_error_and_signs():
    v, w = R.kanayama([1, 2, 0.5], [1, 2, 0.5], 0.4, 0.3)
    assert (v, w) == pytest.approx((0.4, 0.3))
    # reference ahead -> faster; reference to the left -> turn left
    v, _ = R.kanayama([0, 0, 0], [0.1, 0, 0], 0.4, 0.0)
    assert v > 0.4
    _, w = R.kanayama([0, 0, 0], [0, 0.1, 0], 0.4, 0.0)
    assert w > 0
    # angle error uses the wrapped difference
    _, w = R.kanayama([0, 0, 2 * np.pi - 0.1], [0, 0, 0.0], 0.4, 0.0)
    assert w > 0


def _track(gains, pose0):
    ref = R.semicircle(20.0, dt=0.1)
    bot = Rosbot(RosbotParams.ideal())
    bot.reset(pose0)
    err = []
    for k in range(len(ref) - 1):
        pose = bot.pose
        err.append(np.linalg.norm(pose[:2] - ref.xy[k]))
        v, w = R.kanayama(pose, ref.poses[k], ref.v[k], ref.omega[k], **gains)
        bot.step([v, w])
    err.append(np.linalg.norm(bot.pose[:2] - ref.xy[-1]))
    return np.array(err)


def test_kanayama_tracks_semicircle_on_ideal_unicycle():
    pose0 = [-0.2, -0.15, 0.4]
    err = _track({}, pose0)
    assert err[0] > 0.2
    assert err[60:].max() < 0.01  # after 6 s
    # without feedback the offset persists: the test can fail
    err_ff = _track({"kx": 0.0, "ky": 0.0, "ktheta": 0.0}, pose0)
    assert err_ff[60:].max() > 0.1


def test_nominal_controller_is_the_law_on_the_reference():
    ref = R.figure_eight()
    ctrl = R.NominalController(kx=1.0, ky=4.0, ktheta=3.0)
    pose = np.array([0.1, -0.05, 0.6])
    want = R.kanayama(pose, ref.poses[7], ref.v[7], ref.omega[7], 1.0, 4.0, 3.0)
    np.testing.assert_allclose(ctrl.step(7, pose, ref), want)
    assert ctrl.last_target is None and ctrl.name == "Kanayama"
