"""The robot study on a small grid (``koopfast study robot --quick``)."""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest
from koopfast.studies import robot


def _args(out, *extra):
    p = argparse.ArgumentParser()
    robot.add_arguments(p)
    return p.parse_args(["--out", str(out), "--quick", "--no-progress", *extra])


def test_quick_study_writes_finite_results(tmp_path):
    assert robot.main(_args(tmp_path, "--trials", "2")) == 0
    for f in (
        "results.json",
        "input_error.csv",
        "trajectory.csv",
        "report.md",
        "fig6_input_error.png",
        "fig7_trajectory_mse.png",
        "paths.png",
        "input_error_series.png",
    ):
        assert (tmp_path / f).stat().st_size > 0, f
    res = json.loads((tmp_path / "results.json").read_text())
    cfg = robot.RobotStudyConfig.quick()
    rows = res["summary"]["trajectory"]
    assert len(rows) == len(cfg.noise_levels) * len(robot.CONTROLLERS)
    assert all(math.isfinite(r["mse_xy"]) and r["mse_xy"] >= 0 for r in rows)
    du = res["summary"]["input_error"]
    assert len(du) == 2 * len(cfg.noise_levels)
    assert all(math.isfinite(r["mse_true"]) and math.isfinite(r["mse_est_minus_true"]) for r in du)
    # The trajectory table is the mean of the per-trial numbers stored alongside it.
    lv = res["levels"][0]
    per_trial = np.array(lv["trajectory_mse"]["Noisy"])
    row = next(r for r in rows if r["c"] == lv["c"] and r["controller"] == "Noisy")
    np.testing.assert_allclose(row["mse_xy"], per_trial.sum(axis=1).mean())
    # The Nominal controller does not depend on the noise level.
    nom = {r["mse_xy"] for r in rows if r["controller"] == "Nominal"}
    assert len(nom) == 1
    md = (tmp_path / "report.md").read_text()
    assert "Robot study" in md and "fig6_input_error.png" in md


def test_input_errors_are_consistent_with_the_controllers():
    cfg = robot.RobotStudyConfig.quick(noise_levels=(1.0,), n_test_trials=1)
    res = robot.run_study(cfg)
    lv = res["levels"][0]
    tr = lv["trajectories"]["Proposed"][0]
    e = lv["input_errors"][0]
    # Along the Proposed run, u(K_n) - estimate is the command the Proposed controller applied.
    noisy_minus_est = e["true"] - e["estimated"]  # = u(K_n - dK) - u(K)
    assert noisy_minus_est.shape == tr.commands.shape
    assert np.all(np.isfinite(e["true"])) and np.all(np.isfinite(e["estimated"]))


def test_bad_arguments_are_usage_errors(tmp_path):
    from koopfast.studies import StudyUsageError

    with pytest.raises(StudyUsageError):
        robot.config_from_args(_args(tmp_path, "--noise", "0.5,abc"))
    with pytest.raises(StudyUsageError):
        robot.config_from_args(_args(tmp_path, "--noise", "-1"))
    with pytest.raises(StudyUsageError):
        robot.config_from_args(_args(tmp_path, "--trials", "0"))
    cfg = robot.config_from_args(_args(tmp_path, "--noise", "0.25, 1", "--seed", "7"))
    assert cfg.noise_levels == (0.25, 1.0) and cfg.seed == 7
    with pytest.raises(StudyUsageError):
        robot.config_from_args(_args(tmp_path, "--train-steps", "1"))
    assert robot.config_from_args(_args(tmp_path, "--train-steps", "500")).n_train_steps == 500
