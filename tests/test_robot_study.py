"""The robot study on a small grid (``koopfast study robot --quick``), its decomposition of the
true input error against a direct Monte Carlo, and its plumbing against direct recomputation."""

from __future__ import annotations

import argparse
import csv
import json
import math
import warnings
from dataclasses import replace

import koopfast as kf
import numpy as np
import pytest
from koopfast.robot import KoopmanController, semicircle
from koopfast.robot.training import TrainingProtocol
from koopfast.studies import robot
from koopfast.systems.rosbot import RosbotParams


def _args(out, *extra):
    p = argparse.ArgumentParser()
    robot.add_arguments(p)
    return p.parse_args(["--out", str(out), "--quick", "--no-progress", *extra])


@pytest.fixture(scope="module")
def quick():
    return robot.run_study(robot.RobotStudyConfig.quick())


def test_quick_study_writes_its_outputs(tmp_path, quick):
    summary = robot.write_outputs(quick, tmp_path)
    for f in (
        "results.json",
        "input_error.csv",
        "trajectory.csv",
        "decomposition.csv",
        "calibration.csv",
        "report.md",
        "fig6_input_error.png",
        "fig7_trajectory_mse.png",
        "paths.png",
        "input_error_series.png",
    ):
        assert (tmp_path / f).stat().st_size > 0, f
    with open(tmp_path / "trajectory.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert {"c", "controller", "mse_xy", "estimator", "plant"} <= set(rows[0])
    with open(tmp_path / "input_error.csv") as fh:
        du = list(csv.DictReader(fh))
    assert {"c", "input", "explained", "estimator", "plant"} <= set(du[0])
    cfg = quick["config"]
    # Kanayama, Ideal, Nominal, Noisy; Proposed and Proposed (plain) per estimator
    n_ctrl = 4 + 2 * len(quick["estimators"])
    assert len(summary["trajectory"]) == len(cfg.noise_levels) * n_ctrl
    assert all(math.isfinite(r["mse_xy"]) and r["mse_xy"] >= 0 for r in summary["trajectory"])
    assert len(summary["input_error"]) == 2 * len(cfg.noise_levels) * len(quick["estimators"])
    res = json.loads((tmp_path / "results.json").read_text())
    assert res["plant"]["yaw_gain"] == pytest.approx(1 / 1.106)
    md = (tmp_path / "report.md").read_text()
    assert "Robot study" in md and "fig6_input_error.png" in md and "degraded" in md
    assert "band against the refinement's true error" in md
    with open(tmp_path / "calibration.csv") as fh:
        cal = list(csv.DictReader(fh))
    assert len(cal) == len(cfg.noise_levels) * len(quick["estimators"])
    assert {"rms_z_v", "rms_z_omega", "beyond_2_v", "refinement_in_std_omega"} <= set(cal[0])


def test_tables_are_the_means_of_the_stored_numbers(quick):
    summary = robot.summarize(quick)
    c = quick["config"].noise_levels[0]
    lv = [d for d in quick["draws"] if d["c"] == c]
    per_draw = [np.sum(np.mean(d["trajectory_mse"]["Noisy"], axis=0)) for d in lv]
    row = next(r for r in summary["trajectory"] if r["c"] == c and r["controller"] == "Noisy")
    np.testing.assert_allclose(row["mse_xy"], np.mean(per_draw))
    np.testing.assert_allclose(row["std_xy"], np.std(per_draw, ddof=1))
    # the noise-free controllers do not depend on the noise level
    for name in robot.NOISE_FREE:
        vals = {r["mse_xy"] for r in summary["trajectory"] if r["controller"] == name}
        assert len(vals) == 1
    est = quick["estimators"][0]
    expl = [
        1
        - np.mean((d["estimated"][est][:, 0] - d["true"][:, 0]) ** 2)
        / np.mean(d["true"][:, 0] ** 2)
        for d in lv
    ]
    row = next(
        r
        for r in summary["input_error"]
        if r["c"] == c and r["input"] == "v" and r["estimator"] == est
    )
    np.testing.assert_allclose(row["explained"], np.mean(expl))
    # Relative to Kanayama: per draw, mean and worst; the decisions are shares of the steps.
    kan = np.mean([t.mse().sum() for t in quick["base"]["Kanayama"]])
    rel = next(
        r
        for r in summary["relative"]
        if r["c"] == c and r["controller"] == robot.PROPOSED and r["estimator"] == est
    )
    ratios = [np.mean(np.sum(d["trajectory_mse"][est], axis=1)) / kan for d in lv]
    np.testing.assert_allclose(rel["mean_vs_kanayama"], np.mean(ratios))
    np.testing.assert_allclose(rel["worst_vs_kanayama"], np.max(ratios))
    np.testing.assert_allclose(sum(rel[k] for k in robot.DECISIONS), 1.0)
    plain = next(
        r
        for r in summary["relative"]
        if r["c"] == c and r["controller"] == robot.PLAIN and r["estimator"] == est
    )
    assert plain["trusted"] == 1.0  # the plain layer never gates
    dec = robot.decompose(np.stack([d["true"] for d in lv]))
    drow = next(r for r in summary["decomposition"] if r["c"] == c and r["input"] == "v")
    np.testing.assert_allclose(drow["ceiling"], dec["ceiling"][0])


def test_input_errors_match_a_direct_recomputation(quick):
    """true = u(K_noisy) - u(K_clean), estimated = u(K_noisy) - u(K_noisy - dK), recomputed with
    fresh controllers on models rebuilt from the stored operators."""
    cfg = quick["config"]
    X, U = cfg.protocol.collect(RosbotParams(), (0, 0, 0), rng=0)
    template = kf.EDMDc(kf.Trigonometric(angles=[2], multipliers=[3, 4])).fit(X, U)
    pts = quick["points"]
    idx = np.arange(0, len(pts["x"]), 7)
    kw = dict(horizon=cfg.horizon, weights=cfg.weights, rho=cfg.rho, bounds=cfg.bounds)

    def u_of(k):
        ctrl = KoopmanController(template.with_koopman_operator(k), **kw)
        return np.array([ctrl.refine(pts["x"][i], pts["u_o"][i], pts["target"][i]) for i in idx])

    d = quick["draws"][-1]
    u_clean, u_noisy = u_of(quick["k_clean"]), u_of(d["k_noisy"])
    np.testing.assert_allclose(d["true"][idx], u_noisy - u_clean, atol=1e-9)
    for est, dk in d["delta_koopman"].items():
        np.testing.assert_allclose(
            d["estimated"][est][idx], u_noisy - u_of(d["k_noisy"] - dk), atol=1e-9
        )


def test_the_band_calibration_against_a_direct_recomputation(quick):
    """The calibration table from the stored u* and band, recomputed point by point; the stored
    u* is the plain correction's refinement (true - estimated = u*(K - dK) - u*(K_clean))."""
    summary = robot.summarize(quick)
    u_clean, u_o = quick["u_clean"], quick["points"]["u_o"]
    for d in quick["draws"]:
        for e in quick["estimators"]:
            np.testing.assert_allclose(
                d["refined"][e] - u_clean, d["true"] - d["estimated"][e], atol=1e-12
            )
    checked = 0
    for c, e in [(c, e) for c in quick["config"].noise_levels for e in quick["estimators"]]:
        z, size, per = [], [], []
        for d in (d for d in quick["draws"] if d["c"] == c):
            zd = []
            for i in range(len(u_clean)):
                s = d["band_std"][e][i]
                if s[0] > 0 and s[1] > 0:
                    zd.append([(d["refined"][e][i][j] - u_clean[i][j]) / s[j] for j in (0, 1)])
                    size.append([abs(u_clean[i][j] - u_o[i][j]) / s[j] for j in (0, 1)])
            z += zd
            if zd:  # a draw whose model fell back has no band anywhere
                per.append(math.sqrt(sum(v[1] ** 2 for v in zd) / len(zd)))
        row = next(r for r in summary["calibration"] if r["c"] == c and r["estimator"] == e)
        if not z:
            assert math.isnan(row["rms_z_v"]) and row["with_band"] == 0
            continue
        checked += 1
        z, size = np.array(z), np.array(size)
        np.testing.assert_allclose(row["rms_z_v"], math.sqrt(np.mean(z[:, 0] ** 2)), rtol=1e-12)
        np.testing.assert_allclose(row["rms_z_omega_min"], min(per), rtol=1e-12)
        np.testing.assert_allclose(row["rms_z_omega_max"], max(per), rtol=1e-12)
        np.testing.assert_allclose(row["beyond_2_omega"], np.mean(np.abs(z[:, 1]) > 2))
        np.testing.assert_allclose(row["refinement_in_std_v"], np.median(size[:, 0]))
    assert checked >= 2


def test_decompose_is_unbiased_on_a_known_split():
    """e_d = m + r_d with known m and var(r): over many replications of D = 3 draws the
    decomposition's mean equals the truth (and the naive |mean|^2 would not)."""
    rng = np.random.default_rng(0)
    n, s = 50, 0.7
    m = rng.normal(size=(n, 2)) * np.array([1.0, 0.3])
    reps = [robot.decompose(m + s * rng.normal(size=(3, n, 2))) for _ in range(4000)]
    sysm = np.mean([r["systematic"] for r in reps], axis=0)
    rnd = np.mean([r["random"] for r in reps], axis=0)
    se = np.std([r["systematic"] for r in reps], axis=0) / np.sqrt(len(reps))
    np.testing.assert_allclose(sysm, np.mean(m**2, axis=0), atol=4 * se.max())
    np.testing.assert_allclose(rnd, s**2, rtol=0.01)
    naive_bias = s**2 / 3
    assert np.all(naive_bias > 10 * se)  # the correction is visible at this precision


def test_decompose_against_a_direct_monte_carlo_of_the_layer():
    """On the Koopman layer itself: 400 noise draws of the training data give the Monte Carlo
    mean and variance of the true input error; the decomposition of groups of 5 draws averages
    to them within their standard errors."""
    params = RosbotParams(process_noise_std=0.001)
    X, U = TrainingProtocol(n_trials=4, n_holds=150).collect(params, (0, 0, 0), rng=1)
    d = kf.Trigonometric(angles=[2], multipliers=[3, 4])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        clean = kf.EDMDc(d).fit(X, U)
    ref = semicircle(20.0)
    rng = np.random.default_rng(5)
    ks = np.arange(0, 90, 6)
    poses = ref.poses[ks] + rng.normal(0, 0.03, (len(ks), 3))
    uo = ref.commands[ks] + rng.normal(0, 0.05, (len(ks), 2))
    c_clean = KoopmanController(clean)
    targets = [c_clean.target(k, p, ref) for k, p in zip(ks, poses, strict=True)]

    def u_of(model):
        ctrl = KoopmanController(model)
        return np.array([ctrl.refine(p, u, t) for p, u, t in zip(poses, uo, targets, strict=True)])

    u0 = u_of(clean)
    noise = kf.paper_uniform(0.5, [1.0, 2.0, 0.0])
    errs = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for _ in range(400):
            noisy = kf.EDMDc(d).fit(kf.add_noise(X, noise, rng=rng), U)
            errs.append(u_of(noisy) - u0)
    e = np.array(errs)  # (400, N, 2)
    mc_mean = e.mean(axis=0)
    mc_random = e.var(axis=0, ddof=1).mean(axis=0)
    mc_sys = (mc_mean**2).mean(axis=0) - mc_random / len(e)
    groups = [robot.decompose(e[i : i + 5]) for i in range(0, len(e), 5)]
    for key, want in (("systematic", mc_sys), ("random", mc_random)):
        vals = np.array([g[key] for g in groups])
        se = vals.std(axis=0, ddof=1) / np.sqrt(len(vals))
        assert np.all(np.abs(vals.mean(axis=0) - want) <= 4 * se + 1e-12), (key, vals.mean(0), want)
    assert np.all(mc_sys > 0) and np.all(mc_random > 0)


def test_workers_do_not_change_the_results():
    cfg = robot.RobotStudyConfig.quick(noise_levels=(1.0,), n_test_trials=1)
    one = robot.run_study(cfg, workers=1)
    two = robot.run_study(cfg, workers=2)
    for a, b in zip(one["draws"], two["draws"], strict=True):
        np.testing.assert_array_equal(a["true"], b["true"])
        for est in a["estimated"]:
            np.testing.assert_array_equal(a["estimated"][est], b["estimated"][est])
        # The closed loops too, trust layer included: the expansions' ensemble band is seeded
        # from the root seed (it was drawn unseeded, so that the second-order rows changed from
        # run to run).
        assert a["trajectory_mse"].keys() == b["trajectory_mse"].keys()
        for name in a["trajectory_mse"]:
            np.testing.assert_array_equal(a["trajectory_mse"][name], b["trajectory_mse"][name])
            assert a["decisions"][name]["counts"] == b["decisions"][name]["counts"]


def test_plants_and_arguments(tmp_path):
    from koopfast.studies import StudyUsageError

    deg = robot.plant_params("degraded", 0.0)
    assert (deg.yaw_gain, deg.distance_gain) == (0.7, 0.8)
    assert deg.v_max == RosbotParams().v_max  # otherwise the same robot
    cfg = robot.config_from_args(
        _args(tmp_path, "--plant", "degraded", "--draws", "3", "--train-steps", "120")
    )
    assert cfg.plant == "degraded" and cfg.n_draws == 3 and cfg.protocol.n_holds == 120
    cfg = robot.config_from_args(_args(tmp_path, "--noise", "0.25, 1", "--seed", "7"))
    assert cfg.noise_levels == (0.25, 1.0) and cfg.seed == 7
    assert robot.config_from_args(_args(tmp_path, "--reference", "figure_eight")).reference == (
        "figure_eight"
    )
    assert robot.config_from_args(_args(tmp_path, "--trust-level", "0.8")).trust_level == 0.8
    # the study hands its level to the core's layer (which owns the rule: an invalid one raises)
    from koopfast.systems.rosbot import collect_rosbot

    cfg = robot.RobotStudyConfig.quick()
    model = kf.EDMDc(robot.dictionary(cfg)).fit(*collect_rosbot(2, 100, rng=0))
    with pytest.raises(ValueError, match="trust_level must be a confidence level in"):
        robot.trials.controller(model, replace(cfg, trust_level=1.5))
    for bad in (
        ("--noise", "0.5,abc"),
        ("--noise", "-1"),
        ("--trials", "0"),
        ("--draws", "1"),
        ("--train-steps", "1"),
        ("--horizon", "0"),
        ("--trust-level", "1"),
        ("--trust-level", "0"),
        ("--workers", "0"),
    ):
        with pytest.raises(StudyUsageError):
            robot.config_from_args(_args(tmp_path, *bad))
    with pytest.raises(SystemExit):
        _args(tmp_path, "--plant", "tank")


def test_main_runs_the_cli(tmp_path):
    assert robot.main(_args(tmp_path, "--trials", "1", "--no-figures", "--noise", "1.0")) == 0
    assert (tmp_path / "report.md").exists() and not (tmp_path / "paths.png").exists()


def test_the_ensemble_band_is_seeded_by_the_root_seed():
    # The second-order estimator's trust layer uses its ensemble band (noise draws); at a small
    # noise level the band shrinks the refinement, so an unseeded ensemble changes the closed loop
    # from run to run.
    cfg = robot.RobotStudyConfig.quick(
        noise_levels=(0.25,), n_draws=1, n_test_trials=1, estimators=("second_order",)
    )
    one, two = robot.run_study(cfg), robot.run_study(cfg)
    a, b = one["draws"][0], two["draws"][0]
    assert a["decisions"]["second_order"]["counts"]["shrunk"] > 0
    np.testing.assert_array_equal(
        a["trajectory_mse"]["second_order"], b["trajectory_mse"]["second_order"]
    )
    other = robot.run_study(replace(cfg, seed=cfg.seed + 1))["draws"][0]
    assert not np.array_equal(
        other["trajectory_mse"]["second_order"], a["trajectory_mse"]["second_order"]
    )
