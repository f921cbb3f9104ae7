"""Command-line hardening of ``koopfast study vdp|robot|all`` (issue 9 item 5): every option is
checked before any work, bad values give one line on stderr and exit code 2, the bounds are
stated, and output keys cannot collide."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from koopfast.cli import main
from koopfast.studies import options, vdp

# (study, extra arguments, a phrase of the one-line message)
BAD = [
    # --out "" would write into the current folder
    ("vdp", ["--out", ""], "--out: give an output folder"),
    ("vdp", ["--out", "  "], "--out: give an output folder"),
    ("robot", ["--out", ""], "--out: give an output folder"),
    ("all", ["--out", ""], "--out: give an output folder"),
    # huge or non-finite numbers
    ("vdp", ["--trials", "1e10"], "--trials must be >= 1 and <= 1,000"),
    ("vdp", ["--trials", "10000000000"], "--trials must be >= 1 and <= 1,000"),
    ("vdp", ["--trials", "2.5"], "invalid int value"),
    ("vdp", ["--pairs", "1e30"], "M must be an integer >= 2 and <= 2,000,000"),
    ("vdp", ["--pairs", "1e400"], "not a finite number"),
    ("vdp", ["--pairs", "2000,inf"], "not a number"),
    ("vdp", ["--noise", "nan"], "not a number"),
    ("vdp", ["--noise", "1e300"], "c must be a finite number >= 1e-06 and <= 10"),
    ("vdp", ["--noise", "0"], "c must be a finite number > 0"),
    ("vdp", ["--test-steps", "1e12"], "--test-steps must be >= 1 and <= 100,000"),
    ("vdp", ["--test-steps", "0"], "--test-steps must be >= 1"),
    ("vdp", ["--samples", "1e9"], "--samples must be >= 0 and <= 1,000"),
    ("vdp", ["--samples", "-1"], "--samples must be >= 0"),
    ("vdp", ["--blocks", "1"], "--blocks must be >= 2"),
    ("vdp", ["--blocks", "50", "--pairs", "40"], "M must be >= --blocks (50)"),
    ("vdp", ["--chunk-pairs", "5"], "--chunk-pairs must be >= --blocks (20)"),
    ("vdp", ["--band-k", "nan"], "invalid float value"),
    ("vdp", ["--band-k", "1e9"], "--band-k must be >= 0.001 and <= 100"),
    ("vdp", ["--connect-timeout", "inf"], "invalid float value"),
    ("vdp", ["--workers", "1e6"], "--workers must be >= 1 and <= 256"),
    ("vdp", ["--seed", "-1"], "--seed must be >= 0"),
    ("vdp", ["--seed", str(2**64)], "--seed must be >= 0 and <= 18,446,744,073,709,551,615"),
    # the grid as a whole
    ("vdp", ["--trials", "1000"], "the grid has 12,000 trials, at most 10,000"),
    ("vdp", ["--trials", "100", "--test-steps", "1e5"], "at most 2,000,000 are allowed"),
    ("vdp", ["--pairs", ",".join(str(100 + i) for i in range(101))], "at most 100 values"),
    # an empty list is not the default grid
    ("vdp", ["--pairs", ""], "--pairs: give at least one value"),
    ("vdp", ["--noise", " , "], "--noise: give at least one value"),
    ("vdp", ["--pairs", "2000,2e3"], "the value 2000 is given twice"),
    ("vdp", ["--noise", "0.1,0.1000000001"], "differ by less than 1e-9"),
    # robot
    ("robot", ["--seed", "-1"], "--seed must be >= 0"),
    ("robot", ["--noise", "1e300"], "c must be a finite number >= 0 and <= 10"),
    ("robot", ["--noise", "inf"], "not a number"),
    ("robot", ["--noise", ""], "--noise: give at least one value"),
    ("robot", ["--noise", "0.5,0.5"], "the value 0.5 is given twice"),
    ("robot", ["--draws", "1e10"], "--draws must be >= 2 and <= 1,000"),
    ("robot", ["--trials", "1e10"], "--trials must be >= 1 and <= 1,000"),
    ("robot", ["--train-steps", "1e9"], "--train-steps must be >= 2 and <= 100,000"),
    ("robot", ["--train-trials", "1000", "--train-steps", "1e5"], "at most 2,000,000"),
    ("robot", ["--horizon", "1e6"], "--horizon must be >= 1 and <= 100"),
    ("robot", ["--workers", "0"], "--workers must be >= 1"),
    # study all checks every study's options before running any
    ("all", ["--seed", "-1"], "--seed must be >= 0"),
    ("all", ["--workers", "1e9"], "--workers must be >= 1 and <= 256"),
]


def _env() -> dict:
    """This environment with an absolute PYTHONPATH (the subprocesses run elsewhere)."""
    paths = os.environ.get("PYTHONPATH", "").split(os.pathsep)
    return {**os.environ, "PYTHONPATH": os.pathsep.join(os.path.abspath(p) for p in paths if p)}


@pytest.mark.parametrize("study, extra, needle", BAD)
def test_bad_option_is_one_line_with_exit_code_2(
    tmp_path, capsys, monkeypatch, study, extra, needle
):
    monkeypatch.chdir(tmp_path)  # nothing may be written here, nor in --out
    out = ["--out", str(tmp_path / "o")] if "--out" not in extra else []
    rc = main(["study", study, *out, *extra, "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert len(err.strip().splitlines()) == 1 and needle in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) in ([], ["o"])
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())


@pytest.mark.parametrize(
    "extra, needle",
    [
        (["--out", ""], "--out: give an output folder"),
        (["--trials", "1e10"], "--trials must be >= 1 and <= 1,000"),
        (["--pairs", ""], "--pairs: give at least one value"),
    ],
)
def test_bad_option_through_a_subprocess(tmp_path, extra, needle):
    """The installed entry point, in a fresh interpreter, in a folder that must stay empty."""
    args = ["--out", str(tmp_path / "o")] if "--out" not in extra else []
    p = subprocess.run(
        [sys.executable, "-m", "koopfast", "study", "vdp", *args, *extra],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env=_env(),
    )
    assert p.returncode == 2, p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and needle in p.stderr
    assert p.stdout == "" and list(tmp_path.iterdir()) == []


def test_robot_negative_seed_through_a_subprocess(tmp_path):
    p = subprocess.run(
        [sys.executable, "-m", "koopfast", "study", "robot", "--out", "o", "--seed", "-1"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
        env=_env(),
    )
    assert p.returncode == 2 and "--seed must be >= 0" in p.stderr
    assert len(p.stderr.strip().splitlines()) == 1 and list(tmp_path.iterdir()) == []


def test_noise_levels_that_print_alike_keep_their_own_arrays(tmp_path):
    """0.1 and 0.1000001 print alike with %g; each keeps its own arrays and table rows."""
    levels = (0.1, 0.1000001)
    rc = main(
        [
            "study",
            "vdp",
            "--out",
            str(tmp_path),
            "--pairs",
            "100",
            "--noise",
            ",".join(map(repr, levels)),
            "--trials",
            "1",
            "--samples",
            "2",
            "--test-steps",
            "5",
            "--workers",
            "1",
            "--no-progress",
            "--no-figures",
        ]
    )
    assert rc == 0
    arrays = np.load(tmp_path / "arrays.npz")
    doc = json.loads((tmp_path / "results.json").read_text())
    for c, trial in zip(levels, doc["trials"], strict=True):
        assert trial["spec"]["c"] == c
        tag = vdp.array_tag(100, c, 0)
        got = arrays[f"{tag}/true"]
        mse_true = trial["metrics"]["second_order"]["x2"]["mse_true"]
        assert np.mean(got[:, 1] ** 2) == pytest.approx(mse_true, rel=1e-12)
    assert len({k.split("/")[0] for k in arrays.files}) == 2
    text = (tmp_path / "report.md").read_text()
    assert "| 0.1000001 |" in text and "| 0.1 |" in text


def test_pivot_columns_of_grid_values_that_print_alike_stay_apart():
    agg = [
        {"estimator": "deconvolved", "M": M, "c": c, "ratio_x2": float(i)}
        for i, (M, c) in enumerate([(1234567, 0.1), (1234568, 0.1), (1234567, 0.1000001)])
    ]
    rows = vdp.tables.pivot(agg, "ratio_x2", ["deconvolved"], [1234567, 1234568], [0.1, 0.1000001])
    assert [r["c"] for r in rows] == ["0.1", "0.1000001"]
    assert rows[0]["M=1234567"] == 0.0 and rows[0]["M=1234568"] == 1.0
    assert rows[1]["M=1234567"] == 2.0 and rows[1]["M=1234568"] is None


def test_number_parsers():
    assert options.integer("2e4") == 20000 and options.integer(" 12 ") == 12
    assert options.integer(str(10**40)) == 10**40  # exact, then refused by its bound
    assert options.number("1e-3") == 1e-3
    for bad in ("1.5", "nan", "inf", "", "1e400", "0x10", "two"):
        with pytest.raises(Exception, match="invalid int value"):
            options.integer(bad)
    for bad in ("nan", "-inf", "", "1e400"):
        with pytest.raises(Exception, match="invalid float value"):
            options.number(bad)
    assert options.parse_list("2000, 1e4,2e4", int, "--pairs") == (2000, 10000, 20000)
    assert options.show(2**64 - 1) == "18,446,744,073,709,551,615"
    assert options.show(10**40) == "about 1e40" and options.show(0.25) == "0.25"


def test_programmatic_configs_are_bounded_too(tmp_path):
    """``run_study`` validates its config itself (the bounds do not depend on the CLI)."""
    from koopfast.studies import StudyUsageError, robot

    with pytest.raises(StudyUsageError, match="--trials must be >= 1 and <= 1,000"):
        vdp.run_study(vdp.StudyConfig(trials=10**10), tmp_path / "v", progress=False)
    assert not (tmp_path / "v").exists()
    with pytest.raises(StudyUsageError, match="seed must be >= 0"):
        robot.run_study(robot.RobotStudyConfig(seed=-1))
    with pytest.raises(StudyUsageError, match="n_draws must be >= 1 and <= 1,000"):
        robot.run_study(robot.RobotStudyConfig(n_draws=10**9))


def test_study_all_validates_every_study_before_running_any(tmp_path, capsys, monkeypatch):
    """An option that only the second study (robot) refuses stops ``study all`` before the first
    (vdp) runs or anything is written."""
    from koopfast.studies import robot

    monkeypatch.setitem(robot.config.LIMITS, "seed", (5, 10))  # vdp takes seed 3, robot not
    ran = []
    monkeypatch.setattr(vdp, "main", lambda args: ran.append(args) or 0)
    rc = main(["study", "all", "--out", str(tmp_path / "a"), "--quick", "--seed", "3"])
    assert rc == 2 and "--seed must be >= 5 and <= 10, got 3" in capsys.readouterr().err
    assert ran == [] and not Path(tmp_path / "a").exists()
