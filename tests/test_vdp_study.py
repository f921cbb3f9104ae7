"""Tests of the Van der Pol study runner (koopfast.studies.vdp), the report helpers and the CLI."""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
from koopfast.cli import main
from koopfast.studies import STUDIES, load_study, vdp
from koopfast.studies import report as rp

SMALL = ["--pairs", "200,400", "--noise", "0.1,0.3", "--trials", "2", "--samples", "4"]


def _spec(**kw):
    """A trial spec; ``kw`` sets the cell (n_pairs, c, trial, misspecification) or a setting of
    its study's config."""
    cell = {"n_pairs": 300, "c": 0.2, "trial": 0}
    cell |= {k: kw.pop(k) for k in ("n_pairs", "c", "trial", "misspecification") if k in kw}
    config = vdp.StudyConfig(**({"seed": 5, "n_test": 20, "n_samples": 6} | kw))
    return vdp.TrialSpec(config=config, **cell)


def _flat(res: dict, exclude: tuple[str, ...] = ()) -> np.ndarray:
    """Every number of a trial result that must be reproducible, as one vector (without the
    bands and arrays named in ``exclude``)."""
    vals = [
        res["metrics"][e][s][k]
        for e in vdp.ESTIMATORS
        for s in vdp.STATES
        for k in ("mse", "mse_true", "ratio")
    ]
    vals += [
        res["bands"][b][s][k]
        for b in vdp.BANDS
        for s in vdp.STATES
        for k in ("coverage", "width", "calibration")
        if b not in exclude
    ]
    arrs = [np.ravel(res["arrays"][k]) for k in sorted(res["arrays"]) if k not in exclude]
    return np.concatenate([np.asarray(vals, float), *arrs])


def _poly_features(Z: np.ndarray, degree: int = 3) -> np.ndarray:
    """Independent numpy monomials in koopfast's documented order (by degree, then
    combinations_with_replacement)."""
    cols = [np.ones(len(Z))]
    for d in range(1, degree + 1):
        for idx in itertools.combinations_with_replacement(range(Z.shape[1]), d):
            cols.append(np.prod(Z[:, list(idx)], axis=1))
    return np.column_stack(cols)


def _numpy_K(X, U):
    P = _poly_features(np.hstack([X, U]))
    return np.linalg.lstsq(P[:-1], P[1:], rcond=None)[0]


# -- one trial ------------------------------------------------------------------------------------
def test_trial_true_error_matches_an_independent_numpy_fit():
    spec = _spec()
    res = vdp.run_trial(spec)
    data = vdp.make_data(spec)
    # the data follow the documented construction
    assert data.X.shape == (301, 2) and data.U.shape == (301, 1) and data.Xt.shape == (21, 2)
    np.testing.assert_allclose(data.noise.high, spec.c * np.abs(data.X[0]))
    assert np.all(data.dX >= 0) and np.all(data.dX <= spec.c * np.abs(data.X[0]))
    np.testing.assert_array_equal(data.Xn, data.X + data.dX)
    # true error from an independent least-squares fit on the same data
    Kc, Kn = _numpy_K(data.X, data.U), _numpy_K(data.Xn, data.U)
    Pt = _poly_features(np.hstack([data.Xt[:-1], data.Ut[:-1]]))
    true = Pt @ (Kn - Kc)[:, 1:3]
    scale = np.abs(true).max()
    np.testing.assert_allclose(res["arrays"]["true"], true, rtol=0, atol=1e-6 * scale)
    # the scores are what they claim to be
    for name in vdp.ESTIMATORS:
        est = res["arrays"][name]
        assert est.shape == (20, 2) and np.all(np.isfinite(est))
        for i, s in enumerate(vdp.STATES):
            m = res["metrics"][name][s]
            mse = np.mean((est[:, i] - res["arrays"]["true"][:, i]) ** 2)
            assert m["mse"] == pytest.approx(mse, rel=1e-12)
            assert m["ratio"] == pytest.approx(
                mse / np.mean(res["arrays"]["true"][:, i] ** 2), rel=1e-12
            )
    for band, center in vdp.BANDS.items():
        sd = res["arrays"][
            {vdp.BAND: "std", vdp.JACKKNIFE: "jackknife_std", vdp.ESTIMATED_BAND: "estimated_std"}[
                band
            ]
        ]
        assert sd.shape == (20, 2) and np.all(sd >= 0) and np.any(sd > 0)
        for i, s in enumerate(vdp.STATES):
            miss = res["arrays"]["true"][:, i] - res["arrays"][center][:, i]
            got = res["bands"][band][s]
            assert got["coverage"] == pytest.approx(np.mean(np.abs(miss) <= 2 * sd[:, i]))
            assert got["calibration"] == pytest.approx(
                np.sqrt(np.mean(miss**2) / np.mean(sd[:, i] ** 2))
            )


def test_deconvolved_estimate_is_k_noisy_minus_an_independent_deconvolved_fit():
    """The study's deconvolved estimate is Psi (K_noisy - K_dec) B with K_dec from a numpy
    transcription of method.md (unbiased monomial estimators from the uniform noise's raw
    moments), and its jackknife std comes from leave-one-block-out numpy refits."""
    spec = _spec(n_pairs=400, c=0.3, n_blocks=5)
    res = vdp.run_trial(spec)
    d = vdp.make_data(spec)
    lo, hi = np.zeros(2), np.asarray(d.noise.high, float)
    # raw moments E[e^k] of U[lo, hi], k = 0..6
    mu = [(hi ** (k + 1) - lo ** (k + 1)) / ((k + 1) * (hi - lo)) for k in range(7)]

    def t(w, a, i):  # unbiased estimator of x_i^a from w_i = x_i + e_i (triangular recursion)
        ts = [np.ones_like(w)]
        for b in range(1, a + 1):
            ts.append(w**b - sum(math.comb(b, j) * mu[b - j][i] * ts[j] for j in range(b)))
        return ts[a]

    exps = [np.zeros(3, int)]
    for deg in range(1, 4):
        for idx in itertools.combinations_with_replacement(range(3), deg):
            exps.append(np.bincount(idx, minlength=3))

    def feature(W, U, e):  # unbiased estimate of x1^e0 x2^e1 u^e2
        return t(W[:, 0], e[0], 0) * t(W[:, 1], e[1], 1) * U[:, 0] ** e[2]

    def k_dec(pieces):
        G = sum(
            np.array([[feature(W[:-1], U[:-1], a + b).sum() for b in exps] for a in exps])
            for W, U in pieces
        )
        A = sum(
            np.column_stack([feature(W[:-1], U[:-1], a) for a in exps]).T
            @ np.column_stack([feature(W[1:], U[1:], b) for b in exps])
            for W, U in pieces
        )
        # G_dec may be indefinite: invert its positive part (method.md: drop the non-positive
        # eigenvalues), with the fit's relative cut-off
        lam, V = np.linalg.eigh(G)
        keep = lam > max(1e-12 * lam.max(), 0.0)
        return (V[:, keep] / lam[keep]) @ V[:, keep].T @ A

    Kn = _numpy_K(d.Xn, d.U)
    Pt = _poly_features(np.hstack([d.Xt[:-1], d.Ut[:-1]]))
    want = Pt @ (Kn - k_dec([(d.Xn, d.U)]))[:, 1:3]
    scale = np.abs(res["arrays"]["true"]).max()
    np.testing.assert_allclose(res["arrays"]["deconvolved"], want, rtol=0, atol=1e-6 * scale)
    # the jackknife: leave out the contiguous block j of pairs, refit, spread of the predictions
    M, J = spec.n_pairs, spec.config.n_blocks
    preds = []
    for j in range(J):
        a, b = j * M // J, (j + 1) * M // J  # pairs a .. b-1 left out
        pieces = [(d.Xn[: a + 1], d.U[: a + 1]), (d.Xn[b:], d.U[b:])]
        preds.append(Pt @ k_dec([p for p in pieces if len(p[0]) > 1])[:, 1:3])
    preds = np.array(preds)
    sd = np.sqrt((J - 1) / J * ((preds - preds.mean(axis=0)) ** 2).sum(axis=0))
    np.testing.assert_allclose(res["arrays"]["jackknife_std"], sd, rtol=1e-6, atol=1e-9 * scale)


def test_sensitivity_of_a_given_deconvolved_fit_is_the_librarys_own():
    """``NoiseSensitivity(noisy, noise, deconvolved=dec)`` (what fits merged from chunks use)
    equals the library's own deconvolved sensitivity on the same (unchunked) data."""
    import pickle

    import koopfast as kf

    spec = _spec()
    d = vdp.make_data(spec)
    noisy = kf.EDMDc(kf.Polynomial(3)).fit(d.Xn, d.U)
    sens = kf.NoiseSensitivity(noisy, d.noise, n_blocks=spec.config.n_blocks)
    dec = kf.DeconvolvedEDMDc(kf.Polynomial(3), d.noise, n_blocks=spec.config.n_blocks).fit(
        d.Xn, d.U
    )
    dec = pickle.loads(pickle.dumps(dec))  # as a chunked fit arrives from a worker
    given = kf.NoiseSensitivity(noisy, d.noise, deconvolved=dec)
    x, u = d.Xt[:-1], d.Ut[:-1]
    want = sens.prediction_std(x, u)
    got = given.prediction_std(x, u)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
    np.testing.assert_array_equal(given.delta_koopman_, sens.delta_koopman_)
    other = kf.DeconvolvedEDMDc(kf.Polynomial(3), d.noise).fit(d.Xn[:50], d.U[:50])
    with pytest.raises(kf.ShapeError, match="snapshot pairs"):
        kf.NoiseSensitivity(noisy, d.noise, deconvolved=other)


def test_band_is_undefined_without_an_ensemble():
    res = vdp.run_trial(_spec(n_samples=0))
    assert np.all(res["arrays"]["std"] == 0)
    assert all(np.isnan(res["bands"][vdp.BAND][s]["coverage"]) for s in vdp.STATES)
    # the jackknife band does not depend on the ensemble
    assert all(np.isfinite(res["bands"][vdp.JACKKNIFE][s]["coverage"]) for s in vdp.STATES)


def test_trials_do_not_depend_on_order_grid_or_workers():
    specs = [_spec(n_pairs=m, c=c, trial=t) for m in (150, 250) for c in (0.1, 0.3) for t in (0, 1)]
    forward = vdp.run_trials(specs, workers=1)
    backward = vdp.run_trials(specs[::-1], workers=1)[::-1]
    alone = vdp.run_trial(specs[5])
    for a, b in zip(forward, backward, strict=True):
        np.testing.assert_array_equal(_flat(a), _flat(b))
    np.testing.assert_array_equal(_flat(forward[5]), _flat(alone))
    # noise levels of one (M, trial) share the clean trajectory; trials differ
    d0, d1, d2 = (vdp.make_data(_spec(c=c, trial=t)) for c, t in ((0.1, 0), (0.3, 0), (0.1, 1)))
    np.testing.assert_array_equal(d0.X, d1.X)
    assert not np.array_equal(d0.dX / 0.1, d1.dX / 0.3)
    assert not np.array_equal(d0.X, d2.X)


@pytest.mark.parametrize("M, N", [(300, 97), (300, 100), (7, 1), (5, 50)])
def test_chunks_cover_every_pair_once(M, N):
    pairs = [p for a, b in vdp.chunk_bounds(M, N) for p in range(a, b - 1)]
    assert pairs == list(range(M))
    assert all(b - a >= 2 for a, b in vdp.chunk_bounds(M, N))


def test_chunked_fit_matches_the_full_fit():
    """Everything but the jackknife equals the unchunked trial to rounding (K_deconvolved
    included); the jackknife members differ with chunking (block j is the union of the j-th
    sub-range of every chunk), see the next test."""
    full = vdp.run_trial(_spec())
    chunked = vdp.run_trial(_spec(chunk_pairs=97))
    jk = (vdp.JACKKNIFE, "jackknife_std")
    a, b = _flat(full, exclude=jk), _flat(chunked, exclude=jk)
    np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-9 * np.abs(a).max())
    # one chunk holding every pair: the same blocks, so the same jackknife
    one = vdp.run_trial(_spec(chunk_pairs=300))
    a, b = _flat(full), _flat(one)
    np.testing.assert_allclose(b, a, rtol=1e-6, atol=1e-9 * np.abs(a).max())


def test_chunked_jackknife_leaves_out_the_union_of_the_chunks_sub_blocks():
    """With chunks the jackknife member j is the deconvolved fit without the j-th sub-range of
    every chunk (each chunk of n pairs puts its pair g in block floor(g J / n)): checked against
    refits that leave exactly those pairs out."""
    import koopfast as kf

    spec = _spec(chunk_pairs=97, n_blocks=6)
    res = vdp.run_trial(spec)
    d = vdp.make_data(spec)
    M, J = spec.n_pairs, spec.config.n_blocks
    block = np.concatenate(
        [np.arange(b - 1 - a) * J // (b - 1 - a) for a, b in vdp.chunk_bounds(M, 97)]
    )
    assert block.shape == (M,)
    noisy = kf.EDMDc(kf.Polynomial(3)).fit(d.Xn, d.U)
    members = []
    for j in range(J):
        keep = np.flatnonzero(block != j)  # pairs (m, m + 1) kept
        runs = np.split(keep, np.flatnonzero(np.diff(keep) > 1) + 1)
        xs = [d.Xn[r[0] : r[-1] + 2] for r in runs]
        us = [d.U[r[0] : r[-1] + 2] for r in runs]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", kf.RankWarning)  # a short leave-out refit
            fit = kf.DeconvolvedEDMDc(kf.Polynomial(3), d.noise, n_blocks=1).fit(xs, us)
        members.append(fit.koopman_operator_)
    x, u = d.Xt[:-1], d.Ut[:-1]
    # method.md's jackknife std of p_j = Psi K^(-j) B, written out here
    dev = np.stack([noisy.prediction_error(x, u, k - np.mean(members, axis=0)) for k in members])
    want = np.sqrt((J - 1) / J * np.sum(dev**2, axis=0))
    np.testing.assert_allclose(
        res["arrays"]["jackknife_std"], want, rtol=1e-6, atol=1e-9 * np.abs(want).max()
    )
    # and it is not the unchunked jackknife (contiguous blocks of the whole trajectory)
    full = vdp.run_trial(_spec(n_blocks=6))
    assert not np.allclose(full["arrays"]["jackknife_std"], want, rtol=1e-3)


# -- study folder ---------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def study_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("vdp")
    cfg = vdp.StudyConfig(pairs=(200, 400), noise=(0.1, 0.3), trials=2, n_samples=4, seed=3)
    doc = vdp.run_study(cfg, out, workers=1, progress=False)
    return out, doc


def test_study_writes_complete_outputs(study_dir):
    out, doc = study_dir
    names = {p.name for p in out.iterdir()}
    assert {
        "results.json",
        "trials.csv",
        "summary.csv",
        "arrays.npz",
        "report.md",
        "fig4_mse_ratio.png",
        doc["files"]["fig3"],
    } <= names
    assert not [n for n in names if n.endswith(".tmp")]
    res = json.loads((out / "results.json").read_text())
    assert res["complete"] is True and len(res["trials"]) == 8
    with open(out / "trials.csv") as f:
        rows = list(csv.DictReader(f))
    n_rows = len(vdp.ESTIMATORS) + len(vdp.ESTIMATED) + len(vdp.BANDS)
    assert len(rows) == 8 * n_rows
    assert {r["estimator"] for r in rows} == {*vdp.ESTIMATORS, *vdp.ESTIMATED, *vdp.BANDS}
    with open(out / "summary.csv") as f:
        summary = list(csv.DictReader(f))
    assert len(summary) == 2 * 2 * n_rows
    for p in ("fig4_mse_ratio.png", doc["files"]["fig3"]):
        assert (out / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = (out / "report.md").read_text()
    assert "method.md" in text and "](fig4_mse_ratio.png)" in text and "| estimator |" in text


def test_saved_arrays_reproduce_the_csv_scores(study_dir):
    out, _ = study_dir
    arrays = np.load(out / "arrays.npz")
    with open(out / "trials.csv") as f:
        rows = list(csv.DictReader(f))
    row = next(
        r
        for r in rows
        if r["M"] == "400"
        and r["c"] == "0.3"
        and r["trial"] == "1"
        and r["estimator"] == "second_order"
    )
    true, est = arrays["M400_c0.3_t1/true"], arrays["M400_c0.3_t1/second_order"]
    mse = np.mean((est[:, 1] - true[:, 1]) ** 2)
    assert float(row["mse_x2"]) == pytest.approx(mse, rel=1e-14)
    assert float(row["ratio_x2"]) == pytest.approx(mse / np.mean(true[:, 1] ** 2), rel=1e-14)
    # the aggregate is the mean of the per-trial ratios
    with open(out / "summary.csv") as f:
        agg = next(
            r
            for r in csv.DictReader(f)
            if r["M"] == "400" and r["c"] == "0.3" and r["estimator"] == "second_order"
        )
    trial_ratios = [
        float(r["ratio_x2"])
        for r in rows
        if r["M"] == "400" and r["c"] == "0.3" and r["estimator"] == "second_order"
    ]
    assert float(agg["ratio_x2"]) == pytest.approx(np.mean(trial_ratios), rel=1e-14)


def test_interrupted_run_leaves_no_complete_marker(tmp_path, monkeypatch, study_dir):
    out = tmp_path / "run"
    out.mkdir()
    old = study_dir[0] / "results.json"
    (out / "results.json").write_text(old.read_text())  # a previous complete run

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(vdp, "_write_figures", boom)
    rc = main(["study", "vdp", "--out", str(out), *SMALL, "--workers", "1", "--no-progress"])
    assert rc == 130
    assert not (out / "results.json").exists()
    assert not [p for p in out.iterdir() if p.name.endswith(".tmp")]


def test_interrupted_rerun_leaves_no_old_report(tmp_path, monkeypatch, study_dir):
    # issue 17: a rerun into a finished folder, interrupted after writing new results, left them
    # beside the old report
    out = tmp_path / "run"
    out.mkdir()
    for name in ("results.json", "report.md", "trials.csv"):
        (out / name).write_bytes((study_dir[0] / name).read_bytes())

    def boom(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(vdp, "_write_figures", boom)
    rc = main(["study", "vdp", "--out", str(out), *SMALL, "--workers", "1", "--no-progress"])
    assert rc == 130
    assert not (out / "results.json").exists() and not (out / "report.md").exists()


def test_bad_scheduler_creates_no_folder(tmp_path, capsys):
    # issue 17: the output folder was created before the address was refused
    for study in ("vdp", "all"):
        out = tmp_path / study
        rc = main(["study", study, "--out", str(out), "--scheduler", "not a url", "--quick"])
        err = capsys.readouterr().err
        assert rc == 2 and "not a scheduler address" in err, err
        assert not out.exists()


SIGTERM_CHILD = """
import os, sys, time
from koopfast.studies import executors

def slow(i):
    with open(os.path.join(sys.argv[1], f"pid{i}"), "w") as f:
        f.write(str(os.getpid()))
    time.sleep(60)

if __name__ == "__main__":
    from koopfast.cli import _terminate_as_interrupt
    _terminate_as_interrupt()
    try:
        executors.run_tasks(slow, [0, 1], workers=2, threads_per_worker=1)
    except KeyboardInterrupt:
        print("interrupted")
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="signals and /proc are Linux's")
def test_sigterm_stops_the_pool_workers(tmp_path):
    # issue 17: kill -TERM of the CLI mid-run left its pool workers running
    import signal
    import time

    script = tmp_path / "child.py"
    script.write_text(SIGTERM_CHILD)
    p = subprocess.Popen(
        [sys.executable, str(script), str(tmp_path)], stdout=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 60
    while len(list(tmp_path.glob("pid*"))) < 2 and time.monotonic() < deadline:
        time.sleep(0.1)
    pids = [int(f.read_text()) for f in tmp_path.glob("pid*")]
    assert len(pids) == 2
    p.send_signal(signal.SIGTERM)
    out, _ = p.communicate(timeout=30)
    assert "interrupted" in out
    deadline = time.monotonic() + 10
    while any(Path(f"/proc/{pid}").exists() for pid in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    alive = [pid for pid in pids if Path(f"/proc/{pid}").exists()]
    for pid in alive:
        os.kill(pid, signal.SIGKILL)
    assert not alive, f"workers {alive} outlived the interrupted parent"


# -- report helpers -------------------------------------------------------------------------------
def test_atomic_writes_keep_the_old_file_on_failure(tmp_path):
    p = tmp_path / "a.json"
    rp.atomic_write_json(p, {"x": np.float64(1.5), "y": [np.nan, np.int64(2)], "z": (1, 2)})
    assert json.loads(p.read_text()) == {"x": 1.5, "y": [None, 2], "z": [1, 2]}
    with pytest.raises(TypeError):
        rp.atomic_write_json(p, {"bad": object()})
    assert json.loads(p.read_text())["x"] == 1.5
    assert [q.name for q in tmp_path.iterdir()] == ["a.json"]


def test_csv_markdown_and_progress(tmp_path):
    rows = [{"a": 1, "b": 0.123456789}, {"a": 2, "c": "x|y"}]
    rp.write_csv(tmp_path / "t.csv", rows)
    with open(tmp_path / "t.csv") as f:
        back = list(csv.DictReader(f))
    assert back == [{"a": "1", "b": "0.123456789", "c": ""}, {"a": "2", "b": "", "c": "x|y"}]
    md = rp.markdown_table(rows, ["a", ("b", "B")]).splitlines()
    assert md == ["| a | B |", "|---|---|", "| 1 | 0.123 |", "| 2 |  |"]
    assert "x\\|y" in rp.markdown_table(rows)
    s = io.StringIO()
    with rp.Progress(20, "work", stream=s) as bar:
        for _ in range(20):
            bar.update()
    lines = s.getvalue().splitlines()
    assert lines[0].startswith("work: [") and "20/20 100%" in lines[-1]
    assert len(lines) <= 12  # not a tty: at most one line per 10 %


# -- command line ---------------------------------------------------------------------------------
def test_cli_in_process(tmp_path, capsys):
    rc = main(
        [
            "study",
            "vdp",
            "--out",
            str(tmp_path),
            *SMALL,
            "--workers",
            "1",
            "--no-progress",
            "--no-figures",
        ]
    )
    assert rc == 0
    shown = capsys.readouterr().out
    assert "M=200" in shown and "2nd order" in shown
    assert json.loads((tmp_path / "results.json").read_text())["complete"] is True


def test_cli_subprocess_with_two_workers_matches_in_process(tmp_path, study_dir):
    out = tmp_path / "sub"
    cmd = [
        sys.executable,
        "-m",
        "koopfast",
        "study",
        "vdp",
        "--out",
        str(out),
        "--pairs",
        "200,400",
        "--noise",
        "0.1,0.3",
        "--trials",
        "2",
        "--samples",
        "4",
        "--seed",
        "3",
        "--workers",
        "2",
        "--no-figures",
    ]
    p = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    assert "vdp trials" in p.stderr and "1st exact" in p.stdout
    a = json.loads((out / "results.json").read_text())
    b = json.loads((study_dir[0] / "results.json").read_text())
    assert a["executor"] == "processes"
    assert [t["metrics"] for t in a["trials"]] == [t["metrics"] for t in b["trials"]]


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--pairs", "1,2000"], "M must be an integer >= 2"),
        (["--pairs", "2000,abc"], "cannot parse"),
        (["--pairs", "2000.5"], "whole numbers"),
        (["--noise", "-0.1"], "c must be a finite number > 0"),
        (["--trials", "0"], "--trials must be >= 1"),
        (["--trials", "two"], "invalid int value"),
        (["--workers", "0"], "--workers must be >= 1"),
        (["--scheduler", "not an address"], "not a scheduler address"),
        (["--scheduler", "tcp://127.0.0.1:9", "--connect-timeout", "1"], "cannot connect"),
    ],
)
def test_bad_input_fails_at_once(tmp_path, capsys, extra, needle):
    if any("tcp://" in e for e in extra):
        pytest.importorskip("distributed")
    out = tmp_path / "o"
    rc = main(["study", "vdp", "--out", str(out), "--no-progress", *extra])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1 and needle in err
    assert not out.exists() or not any(out.iterdir())


def test_unwritable_output_folder(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    rc = main(["study", "vdp", "--out", str(blocker / "sub"), "--quick"])
    err = capsys.readouterr().err
    assert rc == 2 and len(err.strip().splitlines()) == 1 and "output folder" in err


def test_missing_study_and_all(tmp_path, capsys, monkeypatch):
    monkeypatch.delitem(STUDIES, "robot", raising=False)
    monkeypatch.setitem(STUDIES, "nosuch", "koopfast.studies._nosuch_study")
    rc = main(["study", "nosuch", "--out", str(tmp_path / "n")])
    err = capsys.readouterr().err
    assert rc == 2 and "does not exist yet" in err and len(err.strip().splitlines()) == 1
    rc = main(
        [
            "study",
            "all",
            "--out",
            str(tmp_path / "all"),
            "--quick",
            "--workers",
            "1",
            "--no-progress",
        ]
    )
    cap = capsys.readouterr()
    assert rc == 0 and "skipping nosuch" in cap.err
    top = (tmp_path / "all" / "report.md").read_text()
    assert "[vdp](vdp/report.md)" in top and "nosuch: skipped" in top
    assert json.loads((tmp_path / "all" / "vdp" / "results.json").read_text())["complete"]


def test_registered_studies():
    assert STUDIES["vdp"] == "koopfast.studies.vdp" and STUDIES["robot"] == "koopfast.studies.robot"
    assert load_study("vdp") is vdp


# -- Dask -----------------------------------------------------------------------------------------
def test_dask_cluster_gives_the_local_numbers(tmp_path):
    distributed = pytest.importorskip("distributed")
    specs = [
        _spec(n_pairs=m, c=c, trial=t, chunk_pairs=ch)
        for m in (150, 260)
        for c in (0.1, 0.3)
        for t in (0,)
        for ch in (None, 70)
    ]
    local = vdp.run_trials(specs, workers=1)
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1", dashboard_address=None
    ) as cluster:
        with distributed.Client(cluster) as client:
            remote = vdp.run_trials(specs, client=client)
        out = tmp_path / "cli"
        rc = main(
            [
                "study",
                "vdp",
                "--out",
                str(out),
                "--pairs",
                "150",
                "--noise",
                "0.3",
                "--trials",
                "1",
                "--samples",
                "6",
                "--seed",
                "5",
                "--test-steps",
                "20",
                "--chunk-pairs",
                "70",
                "--scheduler",
                cluster.scheduler_address,
                "--no-progress",
                "--no-figures",
            ]
        )
    assert rc == 0
    for a, b in zip(local, remote, strict=True):
        np.testing.assert_array_equal(_flat(b), _flat(a))  # bitwise
    doc = json.loads((out / "results.json").read_text())
    assert doc["executor"] == "dask"
    want = next(
        r
        for r, s in zip(local, specs, strict=True)
        if (s.n_pairs, s.c, s.config.chunk_pairs) == (150, 0.3, 70)
    )
    assert doc["trials"][0]["metrics"]["second_order"]["x2"]["ratio"] == pytest.approx(
        want["metrics"]["second_order"]["x2"]["ratio"], rel=1e-12
    )


def test_dask_is_not_imported_without_scheduler(tmp_path):
    code = (
        "import sys; from koopfast.cli import main; "
        f"rc = main(['study', 'vdp', '--out', {str(tmp_path)!r}, '--pairs', '100', '--noise', "
        "'0.2', '--trials', '1', '--workers', '1', '--no-progress', '--no-figures']); "
        "assert rc == 0; assert 'distributed' not in sys.modules and 'dask' not in sys.modules"
    )
    p = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, env={**os.environ}
    )
    assert p.returncode == 0, p.stderr
    assert Path(tmp_path, "results.json").exists()
