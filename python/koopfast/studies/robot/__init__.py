"""Robot study (paper Sec. VI-B): hierarchical Koopman tracking with noisy training data.

A simulated ROSbot 2.0 (:mod:`koopfast.systems.rosbot`) stands in for the paper's Gazebo robot.

* Plants: ``rosbot`` (the default: speed limit 1 m/s, 1.5 m/s^2 ramp, yaw-rate gain 1/1.106,
  distance gain 1/1.042) and ``degraded`` (the same robot with yaw-rate gain 0.7 and distance
  gain 0.8: worn tyres, a slipping drive), where a model learned from data has more to correct.
* Model: EDMDc on ``z = [x, y, theta, v, omega]`` with the unicycle's physics in the dictionary,
  ``Psi = [1, x, y, theta, v, omega, sin th, cos th, v sin th, v cos th, omega sin th,
  omega cos th]`` (``Trigonometric(angles=[2], multipliers=[3, 4])``, Q = 12).
* Training (:class:`koopfast.robot.training.TrainingProtocol`): 10 open-loop trials of 300 holds
  from the test's start pose with chattering commands; noise on x and y uniform on
  ``[0, c max|reference|]`` (``paper_uniform``), ``n_draws`` independent noise draws per level.
* Controllers (:mod:`koopfast.robot`): Kanayama alone; the Koopman layer on the ideal unicycle
  (``Ideal``: its model is fitted to the same protocol run on the ideal unicycle, no robot data);
  ``Nominal`` (K from the clean data), ``Noisy`` (K from noisy data), ``Proposed`` (noisy K
  corrected by ``NoiseSensitivity``, once per estimator: the library's default and the paper's
  second-order form), with the trust layer (``trust="band"``, the default); ``Proposed (plain)``
  is the paper's plain correction (``trust=None``). The layer holds the input for ``H = 3`` holds
  and aims at the reference ``H`` holds ahead, with position-only weights.
* Test: a reference path (the paper's semicircle ``[sin(2 pi t / T), 1 - cos(2 pi t / T)]`` for
  ``T / 2``, ``T = 20 s``, by default), 10 trials (initial offset and process-noise seed per
  trial, the same for every controller and draw).
* Reported: the input error ``u(K_noisy) - u(K_clean)`` (true) against its estimate
  ``u(K_noisy) - u(K_noisy - dK)`` at the states, nominal inputs and targets of the Nominal runs
  (the same points for every draw, so the true error splits exactly into its mean over the noise
  draws, the systematic part, and the rest, the random part; paper Fig. 6), and the trajectory
  MSE in x and y of every controller (paper Fig. 7), as mean and standard deviation over draws,
  and every noisy controller's per-draw MSE relative to Kanayama's (mean and worst draw) with the
  trust layer's decisions (how often it shrank or fell back).

Modules: :mod:`.config` (plants and settings), :mod:`.trials` (seeds, controllers, one noise
draw), :mod:`.tables` (summaries, decomposition, checks), :mod:`.figures`, :mod:`.text` (the
report), :mod:`.cli` (the options); this package runs the study and writes its folder. The noise
draws run in this process or in local worker processes (:mod:`koopfast.studies.executors`).
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ...robot.control import Trajectory
from ...robot.tracking import NominalController
from ...systems.rosbot import RosbotParams
from .. import report as rp
from ..executors import run_tasks
from ..figures import save_figure
from ..options import output_folder
from .cli import add_arguments, config_from_args
from .config import PLANTS, RobotStudyConfig, dictionary, plant_params, reference
from .figures import (
    figure_input_error,
    figure_input_error_series,
    figure_paths,
    figure_trajectory_mse,
)
from .tables import checks, decompose, explained, summarize
from .text import report_markdown
from .trials import (
    DECISIONS,
    INPUTS,
    NOISE_FREE,
    PLAIN,
    PROPOSED,
    DrawTask,
    controller,
    estimator_order,
    fit,
    refine_all,
    run_draw,
    run_trials,
    seeds,
    test_cases,
)

__all__ = [
    "DECISIONS",
    "INPUTS",
    "NOISE_FREE",
    "PLAIN",
    "PLANTS",
    "PROPOSED",
    "DrawTask",
    "RobotStudyConfig",
    "add_arguments",
    "checks",
    "config_from_args",
    "decompose",
    "main",
    "plant_params",
    "run_draw",
    "run_study",
    "summarize",
    "write_outputs",
]


def run_study(cfg: RobotStudyConfig, progress=None, workers: int = 1) -> dict:
    """Runs the study; returns a dict of plain numbers and arrays (see :func:`write_outputs`).

    Parameters
    ----------
    cfg : RobotStudyConfig
    progress : callable (total, desc) -> context manager with ``update()``, optional
    workers : int
        Local processes for the noise draws (1 = in this process). The results do not depend
        on it.
    """
    cfg.validate()
    t_start = time.perf_counter()
    prog = progress or (lambda total, desc: rp.Progress(total, desc, disable=True))
    ss = seeds(cfg.seed)
    params = plant_params(cfg.plant, cfg.process_noise_std)
    ref = reference(cfg, params.hold)
    start = ref.start_pose
    X, U = cfg.protocol.collect(params, start, rng=np.random.default_rng(ss["train"]))
    Xi, Ui = cfg.protocol.collect(
        RosbotParams.ideal(params.hold, params.rate),
        start,
        rng=np.random.default_rng(ss["ideal"]),
    )
    scale = np.array([np.max(np.abs(ref.xy[:, 0])), np.max(np.abs(ref.xy[:, 1])), 0.0])
    clean, ideal = fit(X, U, cfg), fit(Xi, Ui, cfg)
    cases = test_cases(cfg, start)
    n_draw_tasks = len(cfg.noise_levels) * cfg.n_draws
    with prog(3 + n_draw_tasks, f"robot study ({cfg.plant})") as bar:
        c_nom = controller(clean, cfg, name="Nominal")
        base: dict[str, list[Trajectory]] = {}
        for name, ctrl in (
            ("Kanayama", NominalController()),
            ("Ideal", controller(ideal, cfg, name="Ideal")),
            ("Nominal", c_nom),
        ):
            base[name] = run_trials(ctrl, params, ref, cases)
            bar.update()
        # Evaluation points of the input errors: along the Nominal runs (noise-free, so the same
        # for every draw and estimator).
        nom = base["Nominal"]
        points = {
            "x": np.concatenate([t.poses[:-1] for t in nom]),
            "u_o": np.concatenate([t.nominal for t in nom]),
            "target": np.concatenate([t.targets for t in nom]),
            "trial": np.concatenate([np.full(len(t.commands), i) for i, t in enumerate(nom)]),
        }
        u_clean = refine_all(c_nom, points)
        noise_seeds = ss["noise"].spawn(len(cfg.noise_levels))
        band_seeds = ss["band"].spawn(len(cfg.noise_levels))
        tasks = [
            DrawTask(
                cfg,
                float(c),
                d,
                nss,
                X,
                U,
                scale,
                points,
                u_clean,
                clean.koopman_operator_,
                band_seed=bss,
            )
            for c, level_ss, level_band in zip(
                cfg.noise_levels, noise_seeds, band_seeds, strict=True
            )
            for d, (nss, bss) in enumerate(
                zip(level_ss.spawn(cfg.n_draws), level_band.spawn(cfg.n_draws), strict=True)
            )
        ]
        draws = run_tasks(
            run_draw, tasks, workers=workers, on_done=bar.update, threads_per_worker=1
        )
    used = sorted({u for d in draws for u in d["estimated"]}, key=estimator_order)
    return {
        "config": cfg,
        "reference": ref,
        "params": params,
        "noise_scale": scale,
        "n_pairs": int(clean.n_pairs_),
        "train_spread": [float(np.std(np.vstack(X)[:, i])) for i in range(2)],
        "base": base,
        "k_clean": clean.koopman_operator_,
        "k_ideal": ideal.koopman_operator_,
        "points": points,
        "u_clean": u_clean,
        "draws": draws,
        "estimators": used,
        "requested": draws[0]["requested"] if draws else {},
        "workers": int(workers),
        "seconds": time.perf_counter() - t_start,
    }


def _json_config(cfg: RobotStudyConfig) -> dict:
    d = asdict(cfg)
    d["dictionary"] = repr(dictionary(cfg))
    return d


def write_outputs(
    results: dict, out: str | Path, figures: bool = True, command: str | None = None
) -> dict:
    """Writes ``results.json``, ``input_error.csv``, ``trajectory.csv``, ``decomposition.csv``,
    ``relative.csv`` (each noisy controller against Kanayama, per draw, and the trust layer's
    decisions), ``calibration.csv`` (the trust layer's band against the refinement's true error),
    ``report.md`` and the PNG figures into ``out``; returns the summary."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # The index files go first and come back last: an interrupted rerun never leaves new
    # results beside the old report.
    (out / "report.md").unlink(missing_ok=True)
    (out / "results.json").unlink(missing_ok=True)
    summary = summarize(results)
    chk = checks(results, summary)
    draws_json = [
        {
            "c": d["c"],
            "draw": d["draw"],
            "trajectory_mse": {k: np.asarray(v).tolist() for k, v in d["trajectory_mse"].items()},
            "input_error_mse_true": np.mean(d["true"] ** 2, axis=0).tolist(),
            "explained": {
                e: explained(d["estimated"][e], d["true"]).tolist() for e in d["estimated"]
            },
            "dF_relative_error": d["dF_relative_error"],
            "plain_trajectory_mse": {k: np.asarray(v).tolist() for k, v in d["plain"].items()},
            "decisions": d["decisions"],
        }
        for d in results["draws"]
    ]
    payload = {
        "study": "robot",
        "config": _json_config(results["config"]),
        "plant": asdict(results["params"]),
        "estimators": results["estimators"],
        "requested_estimators": results["requested"],
        "n_pairs": results["n_pairs"],
        "train_spread_xy": results["train_spread"],
        "noise_scale": results["noise_scale"].tolist(),
        "summary": summary,
        "checks": chk,
        "noise_free_trajectory_mse": {
            n: [t.mse().tolist() for t in results["base"][n]] for n in NOISE_FREE
        },
        "draws": draws_json,
        "workers": results["workers"],
        "seconds": results["seconds"],
    }
    rp.write_csv(out / "input_error.csv", summary["input_error"])
    rp.write_csv(out / "trajectory.csv", summary["trajectory"])
    rp.write_csv(out / "decomposition.csv", summary["decomposition"])
    rp.write_csv(out / "relative.csv", summary["relative"])
    rp.write_csv(out / "calibration.csv", summary["calibration"])
    figs = {}
    if figures:
        for fname, fn in (
            ("fig6_input_error.png", lambda: figure_input_error(summary, results["estimators"])),
            ("fig7_trajectory_mse.png", lambda: figure_trajectory_mse(summary)),
            ("paths.png", lambda: figure_paths(results)),
            ("input_error_series.png", lambda: figure_input_error_series(results)),
        ):
            save_figure(fn(), out / fname)
            figs[fname] = fname
    rp.atomic_write_text(out / "report.md", report_markdown(results, summary, chk, figs, command))
    rp.atomic_write_json(out / "results.json", payload)
    return summary


def main(args: argparse.Namespace) -> int:
    """Runs ``koopfast study robot``; returns the exit code (0)."""
    cfg = config_from_args(args)
    out = output_folder(args.out)
    # Before the (long) trials: a rerun interrupted there leaves no old report behind.
    (out / "report.md").unlink(missing_ok=True)
    (out / "results.json").unlink(missing_ok=True)
    progress = None
    if not getattr(args, "no_progress", False):

        def progress(total, desc):
            return rp.Progress(total, desc)

    results = run_study(cfg, progress, workers=int(getattr(args, "workers", 1)))
    summary = write_outputs(
        results,
        out,
        figures=not getattr(args, "no_figures", False),
        command=getattr(args, "command_line", None),
    )
    print(rp.text_table(summary["trajectory"]), file=sys.stderr)
    print(rp.text_table(summary["input_error"]), file=sys.stderr)
    print(rp.text_table(summary["relative"]), file=sys.stderr)
    print(f"report: {out / 'report.md'}")
    return 0
