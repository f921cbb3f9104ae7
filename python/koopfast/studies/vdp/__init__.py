"""The paper's Van der Pol parametric study (Sec. VI-A; method.md "Van der Pol study").

Grid: ``M`` snapshot pairs x noise level ``c`` x trials. One trial:

1. one training trajectory of :func:`koopfast.systems.collect_vanderpol` (``M`` pairs,
   ``x(0) ~ U[-1, 1]^2``, ``u ~ U[-1, 1]``) and a test run of the true system from a random state
   under a random input (``n_test`` steps, same distributions);
2. noise ``U[0, c |x(0)|]`` per state (:func:`koopfast.paper_uniform`) added to the training
   states; clean and noisy models ``EDMDc(Polynomial(degree))`` fitted on the same trajectory;
3. true error ``e_t = Psi(z_t) K(noisy) B - Psi(z_t) K(clean) B`` of the one-step state
   prediction at the visited true test states ``z_t = [x_t, u_t]``, ``t = 0 .. n_test-1``;
4. estimators of ``e_t`` from the noisy model:

   * ``first_order_exact``: ``Psi(z_t) delta_koopman(noisy, dX) B``, ``dX`` the realized noise;
   * ``first_order_mean``: ``NoiseSensitivity(estimator="first_order", n_samples=0)``, the
     noise mean only (the paper's practical form);
   * ``second_order``: ``NoiseSensitivity(estimator="second_order", n_samples=S)``, mean and
     covariance;
   * ``second_order_band``: that estimate with the ensemble's per-step standard deviation
     ``sigma_t`` (``prediction_std``);
   * ``deconvolved``: ``NoiseSensitivity(noisy, noise)``, the library's default:
     ``Psi(z_t) (K(noisy) - K_deconvolved) B`` with ``K_deconvolved`` fitted on unbiased
     estimates of the clean moments (method.md, last section);
   * ``jackknife_band``: that estimate with its block-jackknife standard deviation over
     ``n_blocks`` contiguous blocks of pairs;
   * ``deconvolved_estimated_mean`` / ``deconvolved_estimated``: the deconvolved estimate with
     the noise estimated from the noisy training data (``estimate_noise``), with the true mean
     given / with zero mean assumed (``NoiseSensitivity(noisy, "estimate")``), and
     ``estimated_band``: the latter with its band (jackknife plus the estimate's own standard
     error as ``noise_tolerance``);
   * the misspecification table (``misspecification``: one cell by default, the largest M at
     the c nearest 0.2): the deconvolved estimate given a wrong noise model
     (:data:`MISSPECIFIED`: amplitude +-5/10/20 %, Gaussian of the true moments, zero mean),
     without and with ``noise_tolerance = 0.1``.

Scores per trial, estimator and state ``i``: ``mse = mean_t (est_ti - e_ti)^2`` (paper eq. mse),
``mse_true = mean_t e_ti^2`` and ``ratio = mse / mse_true`` (1 = no better than predicting zero);
for a band, ``coverage = mean_t [|e_ti - est_ti| <= k sigma_ti]`` (``k = 2``),
``width = rms_t(sigma_ti) / rms_t(e_ti)`` and ``calibration = rms_t(e_ti - est_ti) /
rms_t(sigma_ti)``.

Seeds (:func:`koopfast.studies.executors.task_seed`): trial ``(M, trial)`` draws its trajectory
and test run from ``SeedSequence(seed, spawn_key=(M, trial)).spawn(2)``, and its noise and
ensemble from
``SeedSequence(seed, spawn_key=(M, trial, round(1e9 c))).spawn(2)``. Every trial therefore has its
own stream, independent of execution order, worker count, executor and of the rest of the grid,
and the noise levels of one ``(M, trial)`` share the clean trajectory (paired comparison).

Scale-out: trials run in-process, in local processes or on a Dask cluster. With ``chunk_pairs =
N`` the clean and noisy fits are accumulated chunk by chunk (chunk ``k`` covers rows ``[kN,
(k+1)N]`` inclusive, so every pair is in exactly one chunk) with :class:`koopfast.GramAccumulator`
and the deconvolved fit with :class:`koopfast.DeconvolvedAccumulator` (one task per chunk and
fit on Dask), all merged in chunk order. ``K_deconvolved`` and so the deconvolved estimate equal
the unchunked ones to rounding; the jackknife members do not: each chunk splits its own pairs
into the ``n_blocks`` blocks and merging joins block ``j`` of every chunk, so with chunking block
``j`` is a union of sub-ranges rather than one contiguous range, and the jackknife standard
deviation differs slightly. The expansions (first and second order) need the full training
trajectories, so they still run on the full data in the trial's final task.

Modules: :mod:`.trials` (one trial), :mod:`.config` (the grid), :mod:`.tables` (rows, aggregates,
method.md's reference, issue 8's checks), :mod:`.figures` (Fig. 3 and 4), :mod:`.text` (the
report), :mod:`.cli` (the options); this package runs the grid and writes the study folder.
"""

from __future__ import annotations

import argparse
import io
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict
from pathlib import Path

import numpy as np

from .. import report as rp
from ..executors import connect_scheduler, executor_name, run_tasks
from ..figures import save_figure
from ..options import output_folder
from .cli import add_arguments, config_from_args
from .config import StudyConfig, trial_specs
from .figures import figure_case, figure_error, figure_ratio
from .tables import REFERENCE, REFERENCE_COVERAGE, aggregate, checks, trial_rows
from .text import report_markdown, summary_text
from .trials import (
    BAND,
    BANDS,
    DEFAULT,
    ESTIMATED,
    ESTIMATED_BAND,
    ESTIMATORS,
    FITS,
    JACKKNIFE,
    LABELS,
    MISSPECIFIED,
    STATES,
    TrialData,
    TrialSpec,
    accumulate_chunk,
    band_scores,
    chunk_bounds,
    dask_submit,
    finish_trial,
    make_data,
    run_trial,
)

__all__ = [
    "BAND",
    "BANDS",
    "DEFAULT",
    "ESTIMATED",
    "ESTIMATED_BAND",
    "ESTIMATORS",
    "FITS",
    "JACKKNIFE",
    "LABELS",
    "MISSPECIFIED",
    "REFERENCE",
    "REFERENCE_COVERAGE",
    "STATES",
    "StudyConfig",
    "TrialData",
    "TrialSpec",
    "accumulate_chunk",
    "add_arguments",
    "aggregate",
    "array_tag",
    "band_scores",
    "checks",
    "chunk_bounds",
    "config_from_args",
    "finish_trial",
    "main",
    "make_data",
    "run_study",
    "run_trial",
    "run_trials",
    "summary_text",
    "trial_rows",
    "trial_specs",
]


def run_trials(
    specs: Sequence[TrialSpec],
    workers: int = 1,
    client=None,
    on_done: Callable[[], None] | None = None,
) -> list[dict]:
    """Run trials and return their results in the order of ``specs``: in this process
    (``workers=1``), in local processes, or on the Dask cluster of ``client`` (chunked trials
    become task graphs, :func:`dask_submit`). Largest M first for load balancing; the results do
    not depend on the order, the executor or the number of workers."""
    order = sorted(range(len(specs)), key=lambda i: -specs[i].n_pairs)
    return run_tasks(
        run_trial,
        specs,
        workers=workers,
        client=client,
        on_done=on_done,
        order=order,
        submit=dask_submit,
    )


def array_tag(n_pairs: int, c: float, trial: int) -> str:
    """The prefix ``M{M}_c{c}_t{trial}`` of a trial's arrays in ``arrays.npz``: ``c`` in its
    shortest exact form (``repr``), so distinct noise levels never share a key (``0.1`` stays
    ``0.1``; ``0.1000001`` is not rounded onto it)."""
    return f"M{int(n_pairs)}_c{float(c)!r}_t{int(trial)}"


def _save_arrays(path: Path, results: Sequence[dict]) -> None:
    arrays = {}
    for r in results:
        sp = r["spec"]
        tag = array_tag(sp["n_pairs"], sp["c"], sp["trial"])
        for key, a in r["arrays"].items():
            name = f"{tag}/{key}"
            if name in arrays:  # unreachable with distinct specs; never overwrite silently
                raise RuntimeError(f"two trials share the array key {name!r}")
            arrays[name] = np.asarray(a)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]  # names, not flags
    rp.atomic_write_bytes(path, buf.getvalue())


def _write_figures(out: Path, results, agg, cfg: StudyConfig) -> dict[str, str]:
    M, c = figure_case(cfg.pairs, cfg.noise)
    files = {"fig3": f"fig3_error_M{M}_c{c!r}.png", "fig4": "fig4_mse_ratio.png"}
    save_figure(figure_error(results, M, c, cfg.coverage_k), out / files["fig3"])
    save_figure(figure_ratio(agg, cfg.pairs, cfg.noise), out / files["fig4"])
    return files


def run_study(
    cfg: StudyConfig,
    out: str | os.PathLike,
    workers: int = 1,
    client=None,
    progress: bool = True,
    argv: str = "koopfast study vdp",
) -> dict:
    """Run the grid and write the study folder.

    Files: ``arrays.npz``, ``trials.csv``, ``summary.csv``, the figures, ``report.md`` and, last,
    ``results.json`` with ``complete: true`` (removed at the start, so a folder without it holds an
    unfinished run). Every file is written atomically.

    Returns
    -------
    dict
        The content of ``results.json`` (without the arrays).
    """
    cfg.validate()
    out = rp.ensure_writable_dir(out)
    # A rerun first removes the index files of the last one: an interrupted rerun must never
    # leave new results beside the old report.
    (out / "results.json").unlink(missing_ok=True)
    (out / "report.md").unlink(missing_ok=True)
    specs = trial_specs(cfg)
    t0 = time.perf_counter()
    with rp.Progress(len(specs), "vdp trials", disable=not progress) as bar:
        results = run_trials(specs, workers=workers, client=client, on_done=bar.update)
    rows, agg = trial_rows(results), aggregate(results)
    _save_arrays(out / "arrays.npz", results)
    rp.write_csv(out / "trials.csv", rows)
    rp.write_csv(out / "summary.csv", agg)
    figures = _write_figures(out, results, agg, cfg) if cfg.figures else {}
    seconds = time.perf_counter() - t0
    rp.atomic_write_text(
        out / "report.md", report_markdown(cfg, agg, results, figures, seconds, argv)
    )
    doc = {
        "study": "vdp",
        "config": {k: v for k, v in asdict(cfg).items() if k != "extra"},
        "executor": executor_name(workers, client),
        "workers": workers,
        "seconds": seconds,
        "trials": [{k: v for k, v in r.items() if k != "arrays"} for r in results],
        "aggregate": agg,
        "checks": checks(agg, results, sorted(cfg.pairs), list(cfg.noise)),
        "reference": {
            n: {f"{c:g}": {str(m): v for m, v in d.items()} for c, d in e.items()}
            for n, e in REFERENCE.items()
        },
        "reference_coverage": {
            f"{c:g}": {str(m): v for m, v in d.items()} for c, d in REFERENCE_COVERAGE.items()
        },
        "files": {
            "report": "report.md",
            "trials_csv": "trials.csv",
            "summary_csv": "summary.csv",
            "arrays": "arrays.npz",
            **figures,
        },
        "complete": True,
    }
    rp.atomic_write_json(out / "results.json", doc)
    return doc


def main(args: argparse.Namespace) -> int:
    """Run ``koopfast study vdp`` with parsed ``args``; 0 on success. Bad input raises
    :class:`StudyUsageError` before any work."""
    cfg = config_from_args(args)
    out = output_folder(args.out)
    client = connect_scheduler(args.scheduler, args.connect_timeout) if args.scheduler else None
    argv = getattr(args, "command_line", "koopfast study vdp")
    try:
        doc = run_study(
            cfg, out, workers=args.workers, client=client, progress=not args.no_progress, argv=argv
        )
    finally:
        if client is not None:
            client.close()
    print(summary_text(doc["aggregate"], cfg))
    print(
        f"{len(doc['trials'])} trials in {doc['seconds']:.1f} s ({doc['executor']}); "
        f"report: {Path(out) / 'report.md'}"
    )
    return 0
