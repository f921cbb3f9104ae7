"""The robot study's training protocol (koopfast.robot.training): its data against the
distribution it documents."""

from __future__ import annotations

import koopfast as kf
import numpy as np
import pytest
from koopfast.robot.training import TrainingProtocol
from koopfast.systems.rosbot import Rosbot, RosbotParams


def _segments(U: np.ndarray) -> list[tuple[int, float, float]]:
    """(length, v, omega) of the runs of constant commands in U (T, 2)."""
    change = np.flatnonzero(np.any(np.diff(U, axis=0) != 0, axis=1)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(U)]])
    return [(int(e - s), float(U[s, 0]), float(U[s, 1])) for s, e in zip(starts, ends, strict=True)]


def _ks_uniform(x: np.ndarray, lo: float, hi: float) -> float:
    """Kolmogorov-Smirnov distance of the sample x to U[lo, hi]."""
    x = np.sort((np.asarray(x) - lo) / (hi - lo))
    n = len(x)
    i = np.arange(1, n + 1)
    return float(max(np.max(i / n - x), np.max(x - (i - 1) / n)))


def test_defaults_are_the_documented_protocol():
    p = TrainingProtocol()
    assert (p.n_trials, p.n_holds) == (10, 300)
    assert p.v_range == (0.0, 0.6) and p.omega_range == (-1.5, 1.5) and p.hold_steps == (3, 9)


def test_trials_start_at_rest_at_the_start_pose_and_follow_the_plant():
    start = np.array([0.2, -0.1, 0.3])
    params = RosbotParams()
    X, U = TrainingProtocol().collect(params, start, rng=0)
    assert len(X) == len(U) == 10
    for x, u in zip(X, U, strict=True):
        assert x.shape == (301, 3) and u.shape == (301, 2)
        np.testing.assert_array_equal(x[0], start)
        # the recorded commands drive the plant (from rest) through the recorded poses
        np.testing.assert_allclose(Rosbot(params).simulate(start, u[:-1]), x, atol=1e-12)
    # different trials see different commands
    assert not np.array_equal(U[0], U[1])


def test_commands_follow_the_documented_distribution():
    """Segment lengths uniform on {3..9}, v ~ U[0, 0.6], omega ~ U[-1.5, 1.5], all independent;
    checked on 200 trials by a chi-square and Kolmogorov-Smirnov test at the 0.1 % level (the
    critical values are fixed: the test can fail)."""
    p = TrainingProtocol(n_trials=200)
    _, U = p.collect(RosbotParams.ideal(), (0.0, 0.0, 0.0), rng=123)
    lengths, vs, ws = [], [], []
    for u in U:
        seg = _segments(u)
        # every segment but the last (cut by the end of the trial) is complete
        for n, v, w in seg[:-1]:
            lengths.append(n)
            vs.append(v)
            ws.append(w)
        assert 1 <= seg[-1][0] <= 9
        assert sum(s[0] for s in seg) == len(u)
    lengths, vs, ws = np.array(lengths), np.array(vs), np.array(ws)
    assert lengths.min() >= 3 and lengths.max() <= 9
    counts = np.bincount(lengths, minlength=10)[3:10]
    expected = len(lengths) / 7
    chi2 = float(np.sum((counts - expected) ** 2 / expected))
    assert chi2 < 22.46, counts  # chi-square, 6 degrees of freedom, 99.9 %
    assert vs.min() >= 0 and vs.max() <= 0.6 and ws.min() >= -1.5 and ws.max() <= 1.5
    crit = 1.95 / np.sqrt(len(vs))  # Kolmogorov-Smirnov, 99.9 %
    assert _ks_uniform(vs, 0.0, 0.6) < crit
    assert _ks_uniform(ws, -1.5, 1.5) < crit
    # v and omega are drawn independently: their sample correlation is O(1/sqrt(n))
    assert abs(np.corrcoef(vs, ws)[0, 1]) < 3.3 / np.sqrt(len(vs))
    # and a wrong distribution is rejected by the same statistic
    assert _ks_uniform(vs, 0.0, 0.8) > crit


def test_bad_protocols_are_refused():
    with pytest.raises(kf.KoopfastError):
        TrainingProtocol(n_trials=0)
    with pytest.raises(kf.KoopfastError):
        TrainingProtocol(hold_steps=(4, 2))
    with pytest.raises(kf.KoopfastError):
        TrainingProtocol(v_range=(1.0, 0.0))
