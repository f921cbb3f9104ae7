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
     ``n_blocks`` contiguous blocks of pairs.

Scores per trial, estimator and state ``i``: ``mse = mean_t (est_ti - e_ti)^2`` (paper eq. mse),
``mse_true = mean_t e_ti^2`` and ``ratio = mse / mse_true`` (1 = no better than predicting zero);
for the band, ``coverage = mean_t [|e_ti - est_ti| <= k sigma_ti]`` (``k = 2``) and
``width = rms_t(sigma_ti) / rms_t(e_ti)``.

Seeds: trial ``(M, trial)`` draws its trajectory and test run from
``SeedSequence(seed, spawn_key=(M, trial)).spawn(2)``, and its noise and ensemble from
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
"""

from __future__ import annotations

import argparse
import io
import math
import os
import re
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .. import report as rp
from ..deconvolution import DeconvolvedAccumulator, DeconvolvedEDMDc
from ..edmd import EDMDc, GramAccumulator
from ..noise import UniformNoise, add_noise, paper_uniform
from ..sensitivity import NoiseSensitivity, delta_koopman
from ..systems import collect_vanderpol
from . import StudyUsageError

__all__ = [
    "BANDS",
    "ESTIMATORS",
    "REFERENCE",
    "REFERENCE_COVERAGE",
    "StudyConfig",
    "TrialSpec",
    "accumulate_chunk",
    "add_arguments",
    "aggregate",
    "chunk_bounds",
    "finish_trial",
    "jackknife_std",
    "main",
    "make_data",
    "run_study",
    "run_trial",
    "run_trials",
    "trial_rows",
    "trial_specs",
]

#: point estimators of the true error, in report order
ESTIMATORS = ("first_order_exact", "first_order_mean", "second_order", "deconvolved")
BAND = "second_order_band"
JACKKNIFE = "jackknife_band"
#: error bands: name -> the estimator at their center
BANDS = {BAND: "second_order", JACKKNIFE: "deconvolved"}
#: the estimator ``NoiseSensitivity(model, noise)`` uses by default
DEFAULT = "deconvolved"
LABELS = {
    "first_order_exact": "first order, exact noise realization",
    "first_order_mean": "first order, noise mean only",
    "second_order": "second order, noise mean and variance",
    "deconvolved": "deconvolved (library default)",
    BAND: "second order +- k std band (first-order ensemble)",
    JACKKNIFE: "deconvolved +- k std band (block jackknife)",
}
STATES = ("x1", "x2")

FULL_PAIRS = (2000, 10000, 20000, 200000)
FULL_NOISE = (0.1, 0.2, 0.4)
FULL_TRIALS = 5
QUICK_PAIRS = (500, 2000)
QUICK_NOISE = (0.1, 0.4)
QUICK_TRIALS = 2
FIGURE_CASE = (20000, 0.2)

#: method.md's independent numpy reference: MSE(estimate - true) / MSE(true) of the x2 one-step
#: error, mean of 5 seeds; REFERENCE[estimator][c][M]
REFERENCE = {
    "first_order_exact": {
        0.1: {2000: 0.76, 20000: 0.71, 200000: 0.84},
        0.2: {2000: 0.91, 20000: 0.80, 200000: 0.85},
        0.4: {2000: 1.08, 20000: 0.83, 200000: 0.86},
    },
    "first_order_mean": {
        0.1: {2000: 1.01, 20000: 0.70, 200000: 0.74},
        0.2: {2000: 1.12, 20000: 0.76, 200000: 0.71},
        0.4: {2000: 1.98, 20000: 0.88, 200000: 0.77},
    },
    "second_order": {
        0.1: {2000: 0.25, 20000: 0.08, 200000: 0.006},
        0.2: {2000: 0.29, 20000: 0.11, 200000: 0.05},
        0.4: {2000: 1.42, 20000: 0.42, 200000: 0.39},
    },
    "deconvolved": {
        0.1: {2000: 0.22, 20000: 0.056, 200000: 0.001},
        0.2: {2000: 0.12, 20000: 0.018, 200000: 0.001},
        0.4: {2000: 0.11, 20000: 0.014, 200000: 0.001},
    },
}
#: method.md's last table: share of test steps with |true - deconvolved| <= 2 jackknife std
#: (J = 20 blocks), mean of 5 seeds; REFERENCE_COVERAGE[c][M]
REFERENCE_COVERAGE = {
    0.1: {2000: 1.00, 20000: 0.89, 200000: 0.94},
    0.2: {2000: 1.00, 20000: 0.88, 200000: 0.97},
    0.4: {2000: 0.96, 20000: 0.86, 200000: 0.92},
}


# =================================================================================================
# one trial
# =================================================================================================
@dataclass(frozen=True)
class TrialSpec:
    """Everything one trial depends on (it pickles; the trial is a pure function of it).

    Parameters
    ----------
    n_pairs : int, ``M``
    c : float, noise level
    trial : int, trial index
    seed : int, root seed of the study
    n_test : int, test steps
    n_samples : int, ensemble draws of the second-order estimator (0: no band)
    degree : int, polynomial degree of the dictionary
    chunk_pairs : int or None, pairs per chunk for chunked fitting
    coverage_k : float, band half-width in standard deviations
    n_blocks : int, contiguous blocks of pairs of the deconvolved estimator's jackknife
    """

    n_pairs: int
    c: float
    trial: int
    seed: int = 0
    n_test: int = 50
    n_samples: int = 32
    degree: int = 3
    chunk_pairs: int | None = None
    coverage_k: float = 2.0
    n_blocks: int = 20


@dataclass
class TrialData:
    """Training and test data of one trial.

    Attributes
    ----------
    X, Xn, dX : (M + 1, 2) clean states, noisy states ``X + dX``, realized noise
    U : (M + 1, 1) inputs (last row a filler)
    Xt : (n_test + 1, 2), Ut : (n_test + 1, 1) the true test run
    noise : UniformNoise, the noise model ``U[0, c |x(0)|]``
    ensemble_seed : int, seed of the second-order ensemble
    """

    X: np.ndarray
    U: np.ndarray
    Xn: np.ndarray
    dX: np.ndarray
    Xt: np.ndarray
    Ut: np.ndarray
    noise: UniformNoise
    ensemble_seed: int


def _c_key(c: float) -> int:
    return int(round(float(c) * 1e9))


def make_data(spec: TrialSpec) -> TrialData:
    """Simulate the trial's training trajectory and test run and draw its noise (seeded by the
    spec alone)."""
    traj_ss, test_ss = np.random.SeedSequence(
        spec.seed, spawn_key=(spec.n_pairs, spec.trial)
    ).spawn(2)
    noise_ss, ens_ss = np.random.SeedSequence(
        spec.seed, spawn_key=(spec.n_pairs, spec.trial, _c_key(spec.c))
    ).spawn(2)
    X, U = collect_vanderpol(spec.n_pairs, np.random.default_rng(traj_ss))
    Xt, Ut = collect_vanderpol(spec.n_test, np.random.default_rng(test_ss))
    noise = paper_uniform(spec.c, np.abs(X[0]))
    Xn, dX = add_noise(X, noise, np.random.default_rng(noise_ss), return_noise=True)
    seed = int(ens_ss.generate_state(1, np.uint32)[0])
    return TrialData(X, U, np.ascontiguousarray(Xn), np.ascontiguousarray(dX), Xt, Ut, noise, seed)


def _aligned(a: np.ndarray) -> np.ndarray:
    # Arrays deserialized by Dask can be unaligned views of network frames, which the core
    # rejects; copy those (a no-op for ordinary arrays).
    return np.require(a, np.float64, ["C_CONTIGUOUS", "ALIGNED"])


def _aligned_data(d: TrialData) -> TrialData:
    arrays = {k: _aligned(getattr(d, k)) for k in ("X", "U", "Xn", "dX", "Xt", "Ut")}
    return TrialData(**arrays, noise=d.noise, ensemble_seed=d.ensemble_seed)


def _template(spec: TrialSpec):
    from ..dictionary import Polynomial

    return EDMDc(dictionary=Polynomial(degree=spec.degree))


def chunk_bounds(n_pairs: int, chunk_pairs: int) -> list[tuple[int, int]]:
    """Row ranges ``[start, stop)`` of the chunks: chunk ``k`` holds rows ``k N .. min((k+1) N, M)``
    inclusive, i.e. pairs ``k N .. min((k+1) N, M) - 1``; consecutive chunks share one row, so
    every pair is in exactly one chunk."""
    if chunk_pairs < 1:
        raise ValueError(f"chunk_pairs must be >= 1, got {chunk_pairs}")
    return [(s, min(s + chunk_pairs, n_pairs) + 1) for s in range(0, n_pairs, chunk_pairs)]


#: the fits a chunk is accumulated for: clean and noisy plain fits, and the deconvolved fit of
#: the noisy data
FITS = ("clean", "noisy", "deconvolved")


def _deconvolved_template(spec: TrialSpec, noise) -> DeconvolvedEDMDc:
    return DeconvolvedEDMDc(_template(spec).dictionary, noise, n_blocks=spec.n_blocks)


def _accumulator(spec: TrialSpec, which: str, noise, nx: int, nu: int):
    if which == "deconvolved":
        return DeconvolvedAccumulator(_deconvolved_template(spec, noise), nx, nu)
    return GramAccumulator(_template(spec), nx, nu)


def accumulate_chunk(data: TrialData, which: str, k: int, spec: TrialSpec):
    """The sums of chunk ``k`` for one fit (``which`` in :data:`FITS`): the Gram sums of the
    clean or noisy training data (``GramAccumulator``), or the deconvolved sums of the noisy data
    per jackknife block (``DeconvolvedAccumulator``)."""
    if which not in FITS:
        raise ValueError(f"which must be one of {', '.join(FITS)}, got {which!r}")
    X = data.X if which == "clean" else data.Xn
    if spec.chunk_pairs is None:
        raise ValueError("accumulate_chunk needs a spec with chunk_pairs")
    start, stop = chunk_bounds(spec.n_pairs, spec.chunk_pairs)[k]
    acc = _accumulator(spec, which, data.noise, X.shape[1], data.U.shape[1])
    return acc.add(_aligned(X[start:stop]), _aligned(data.U[start:stop]))


def _merge(spec: TrialSpec, which: str, accs, data: TrialData, keep_data: bool = False):
    """Merge the chunk accumulators of one fit in chunk order into a fresh one (the inputs are
    left untouched) and fit; ``keep_data`` keeps the full training data on the model."""
    nx, nu = data.X.shape[1], data.U.shape[1]
    total = _accumulator(spec, which, data.noise, nx, nu)
    for a in accs:
        total.merge(a)
    if total.n_pairs != spec.n_pairs:
        raise RuntimeError(f"chunks hold {total.n_pairs} pairs, expected {spec.n_pairs}")
    return total.to_model(data.Xn, data.U) if keep_data else total.to_model()


def _fit_models(spec, data, clean_accs, noisy_accs) -> tuple[EDMDc, EDMDc]:
    if clean_accs is None:
        return _template(spec).fit(data.X, data.U), _template(spec).fit(data.Xn, data.U)
    clean = _merge(spec, "clean", clean_accs, data)
    # The expansions read the full noisy training trajectory (kept on the model, not refitted).
    noisy = _merge(spec, "noisy", noisy_accs, data, keep_data=True)
    return clean, noisy


def jackknife_std(model: EDMDc, x, u, members: np.ndarray) -> np.ndarray:
    """The block-jackknife standard deviation of the one-step state prediction,
    ``sqrt((J - 1) / J sum_j (p_j - mean_j p_j)^2)`` with ``p_j = Psi(z) K^(-j) B``.

    Parameters
    ----------
    model : EDMDc, any fitted model of the dictionary (only ``Psi`` and ``B`` are used)
    x : (n, nx), u : (n, nu) the points
    members : (J, Q, Q) the leave-one-block-out operators ``K^(-j)``

    Returns
    -------
    (n, nx)

    ``NoiseSensitivity(...).prediction_std`` computes the same from the jackknife of its own
    (unchunked) fit; this form takes the members of a fit merged from chunks
    (``DeconvolvedAccumulator``), which the library cannot yet turn into a sensitivity.
    """
    J = len(members)
    mean = members.mean(axis=0)
    dev = np.stack([model.prediction_error(x, u, k - mean) for k in members])
    return np.sqrt((J - 1) / J * np.sum(dev**2, axis=0))


def _deconvolved(spec, data, noisy, xt, ut, accs) -> tuple[np.ndarray, np.ndarray, int]:
    """The deconvolved estimate at the test points, its jackknife std and the number of
    non-positive eigenvalues of ``G_dec`` dropped."""
    if accs is None:
        s = NoiseSensitivity(noisy, data.noise, n_blocks=spec.n_blocks)  # the library default
        if s.estimator_ != DEFAULT:
            raise RuntimeError(f"NoiseSensitivity used {s.estimator_}: {s.fallback_reason_}")
        return s.prediction_error(xt, ut), s.prediction_std(xt, ut), s.n_dropped_
    dec = _merge(spec, "deconvolved", accs, data)
    est = noisy.prediction_error(xt, ut, noisy.koopman_operator_ - dec.koopman_operator_)
    std = jackknife_std(noisy, xt, ut, dec.jackknife_koopman_)
    return est, std, dec.n_dropped_eigenvalues_


def _scores(est: np.ndarray, true: np.ndarray) -> dict:
    out = {}
    for i, s in enumerate(STATES):
        mse = float(np.mean((est[:, i] - true[:, i]) ** 2))
        mse_true = float(np.mean(true[:, i] ** 2))
        out[s] = {
            "mse": mse,
            "mse_true": mse_true,
            "ratio": mse / mse_true if mse_true > 0 else math.nan,
        }
    return out


def band_scores(center: np.ndarray, std: np.ndarray, true: np.ndarray, k: float) -> dict:
    """Per state: coverage ``mean_t [|true - center| <= k std]``, width ``rms(std) / rms(true)``
    and calibration ``rms(true - center) / rms(std)`` (1 for a calibrated band; above 1 the band
    is too narrow, below 1 too wide). NaN when ``std`` is identically zero (no band)."""
    out = {}
    for i, s in enumerate(STATES):
        if not np.any(std[:, i] > 0):
            out[s] = {"coverage": math.nan, "width": math.nan, "calibration": math.nan}
            continue
        miss = true[:, i] - center[:, i]
        cov = float(np.mean(np.abs(miss) <= k * std[:, i]))
        rms_true = float(np.sqrt(np.mean(true[:, i] ** 2)))
        rms_std = float(np.sqrt(np.mean(std[:, i] ** 2)))
        width = rms_std / rms_true if rms_true > 0 else math.nan
        calibration = float(np.sqrt(np.mean(miss**2))) / rms_std
        out[s] = {"coverage": cov, "width": width, "calibration": calibration}
    return out


def finish_trial(
    spec: TrialSpec, data: TrialData, clean_accs=None, noisy_accs=None, deconvolved_accs=None
) -> dict:
    """Fit (or merge the chunk accumulators, one list per fit of :data:`FITS`, in chunk order),
    estimate and score one trial.

    Returns
    -------
    dict
        ``spec`` (dict), ``metrics[estimator][state]`` (mse, mse_true, ratio),
        ``bands[band][state]`` (coverage, width), ``warnings`` (category -> count), ``ranks``
        (with ``deconvolved_dropped``, the non-positive eigenvalues of ``G_dec`` dropped),
        ``noise_high`` (2,), ``seconds`` and ``arrays``: ``Xt`` (n_test + 1, 2), ``Ut``
        (n_test + 1, 1), ``true`` and one (n_test, 2) array per estimator, ``std`` (n_test, 2)
        of the second-order ensemble and ``jackknife_std`` (n_test, 2).
    """
    t0 = time.perf_counter()
    data = _aligned_data(data)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        clean, noisy = _fit_models(spec, data, clean_accs, noisy_accs)
        xt, ut = data.Xt[:-1], data.Ut[:-1]
        true = noisy.predict(xt, ut) - clean.predict(xt, ut)
        dk = delta_koopman(noisy, data.dX)
        est = {"first_order_exact": noisy.prediction_error(xt, ut, dk)}
        s1 = NoiseSensitivity(noisy, data.noise, estimator="first_order", n_samples=0)
        est["first_order_mean"] = s1.prediction_error(xt, ut)
        s2 = NoiseSensitivity(
            noisy,
            data.noise,
            estimator="second_order",
            n_samples=spec.n_samples,
            random_state=data.ensemble_seed,
        )
        est["second_order"] = s2.prediction_error(xt, ut)
        std = s2.prediction_std(xt, ut)
        est["deconvolved"], jk_std, dropped = _deconvolved(
            spec, data, noisy, xt, ut, deconvolved_accs
        )
    counts: dict[str, int] = {}
    for w in caught:
        counts[w.category.__name__] = counts.get(w.category.__name__, 0) + 1
    return {
        "spec": asdict(spec),
        "metrics": {name: _scores(e, true) for name, e in est.items()},
        "bands": {
            BAND: band_scores(est["second_order"], std, true, spec.coverage_k),
            JACKKNIFE: band_scores(est["deconvolved"], jk_std, true, spec.coverage_k),
        },
        "warnings": counts,
        "ranks": {
            "clean": clean.rank_,
            "noisy": noisy.rank_,
            "first_order_perturbed": s1.perturbed_rank_,
            "second_order_perturbed": s2.perturbed_rank_,
            "deconvolved_dropped": dropped,
        },
        "noise_high": np.asarray(data.noise.high, dtype=float),
        "seconds": time.perf_counter() - t0,
        "arrays": {
            "Xt": data.Xt,
            "Ut": data.Ut,
            "true": true,
            **est,
            "std": std,
            "jackknife_std": jk_std,
        },
    }


def run_trial(spec: TrialSpec) -> dict:
    """One whole trial in this process (chunks, if any, accumulated here in order)."""
    t0 = time.perf_counter()
    data = make_data(spec)
    accs: tuple = (None, None)
    if spec.chunk_pairs is not None:
        n = len(chunk_bounds(spec.n_pairs, spec.chunk_pairs))
        accs = tuple([accumulate_chunk(data, w, k, spec) for k in range(n)] for w in FITS)
    res = finish_trial(spec, data, *accs)
    res["seconds"] = time.perf_counter() - t0
    return res


# =================================================================================================
# executors
# =================================================================================================
def _worker_init(threads: int) -> None:
    # Before the first call into the core: the Rust thread pool reads this once. Results do not
    # depend on the thread count (fixed reduction order in the core).
    os.environ.setdefault("RAYON_NUM_THREADS", str(threads))


def _dask_submit(client, spec: TrialSpec):
    if spec.chunk_pairs is None:
        return client.submit(run_trial, spec, pure=False)
    data = client.submit(make_data, spec, pure=False)
    n = len(chunk_bounds(spec.n_pairs, spec.chunk_pairs))
    accs = [
        [client.submit(accumulate_chunk, data, w, k, spec, pure=False) for k in range(n)]
        for w in FITS
    ]
    return client.submit(finish_trial, spec, data, *accs, pure=False)


def run_trials(
    specs: Sequence[TrialSpec],
    workers: int = 1,
    client=None,
    on_done: Callable[[], None] | None = None,
) -> list[dict]:
    """Run trials and return their results in the order of ``specs``.

    Parameters
    ----------
    specs : list of TrialSpec
    workers : int
        Local processes (1 = in this process); ignored with ``client``.
    client : dask.distributed.Client, optional
        Run on this Dask cluster instead (chunked trials become task graphs).
    on_done : callable, optional
        Called once per finished trial (progress bars).
    """
    results: list[dict | None] = [None] * len(specs)
    # Largest first for load balancing; the results do not depend on the order.
    order = sorted(range(len(specs)), key=lambda i: -specs[i].n_pairs)
    if client is not None:
        from distributed import as_completed

        futs = {_dask_submit(client, specs[i]): i for i in order}
        try:
            for f in as_completed(list(futs)):
                results[futs[f]] = f.result()
                if on_done:
                    on_done()
        except BaseException:
            client.cancel(list(futs))
            raise
    elif workers <= 1 or len(specs) <= 1:
        for i in order:
            results[i] = run_trial(specs[i])
            if on_done:
                on_done()
    else:
        import concurrent.futures as cf
        import multiprocessing as mp

        n = min(workers, len(specs))
        threads = max(1, (os.cpu_count() or 1) // n)
        pool = cf.ProcessPoolExecutor(
            n, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(threads,)
        )
        try:
            futs = {pool.submit(run_trial, specs[i]): i for i in order}
            for f in cf.as_completed(futs):
                results[futs[f]] = f.result()
                if on_done:
                    on_done()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        pool.shutdown(wait=True)
    return results  # type: ignore[return-value]


# =================================================================================================
# tables
# =================================================================================================
def trial_rows(results: Sequence[dict]) -> list[dict]:
    """One row per trial x estimator (the band is its own estimator row)."""
    rows = []
    for r in results:
        sp = r["spec"]
        base = {"M": sp["n_pairs"], "c": sp["c"], "trial": sp["trial"]}
        warn = sum(r["warnings"].values())
        for name in ESTIMATORS:
            row = {**base, "estimator": name}
            for s in STATES:
                m = r["metrics"][name][s]
                row |= {
                    f"mse_{s}": m["mse"],
                    f"mse_true_{s}": m["mse_true"],
                    f"ratio_{s}": m["ratio"],
                }
            rows.append(row | {"warnings": warn})
        for band in BANDS:
            row = {**base, "estimator": band}
            for s in STATES:
                b = r["bands"][band][s]
                row |= {f"{key}_{s}": b[key] for key in ("coverage", "width", "calibration")}
            rows.append(row | {"warnings": warn})
    return rows


def _nanmean(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(v.mean()) if v.size else math.nan


def _nanmedian(v) -> float:
    v = np.asarray(v, dtype=float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


def aggregate(results: Sequence[dict]) -> list[dict]:
    """One row per (M, c, estimator): over trials, the mean and median of the per-trial ratio,
    the ratio of mean MSEs, the mean MSE (the paper's averaged eq. mse) for x2 and x1; for the
    band the mean coverage and width."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["spec"]["n_pairs"], r["spec"]["c"]), []).append(r)
    rows = []
    for (M, c), rs in sorted(groups.items()):
        for name in ESTIMATORS:
            row = {"M": M, "c": c, "estimator": name, "trials": len(rs)}
            for s in STATES:
                m = [r["metrics"][name][s] for r in rs]
                ratios = [x["ratio"] for x in m]
                mse = _nanmean([x["mse"] for x in m])
                mse_true = _nanmean([x["mse_true"] for x in m])
                row |= {
                    f"ratio_{s}": _nanmean(ratios),
                    f"median_ratio_{s}": float(np.nanmedian(ratios))
                    if np.isfinite(ratios).any()
                    else math.nan,
                    f"ratio_of_means_{s}": mse / mse_true if mse_true > 0 else math.nan,
                    f"mse_{s}": mse,
                    f"mse_true_{s}": mse_true,
                }
            rows.append(row)
        for band in BANDS:
            row = {"M": M, "c": c, "estimator": band, "trials": len(rs)}
            for s in STATES:
                for key in ("coverage", "width", "calibration"):
                    row[f"{key}_{s}"] = _nanmean([r["bands"][band][s][key] for r in rs])
                row[f"median_calibration_{s}"] = _nanmedian(
                    [r["bands"][band][s]["calibration"] for r in rs]
                )
            rows.append(row)
    return rows


def _pivot(agg: Sequence[dict], key: str, estimators: Sequence[str], pairs, noise) -> list[dict]:
    """Rows (estimator, c), columns M."""
    look = {(r["estimator"], r["M"], r["c"]): r for r in agg}
    out = []
    for name in estimators:
        for c in noise:
            row = {"estimator": name, "c": c}
            for M in pairs:
                r = look.get((name, M, c))
                row[f"M={M:g}"] = None if r is None else r.get(key)
            out.append(row)
    return out


def _reference_rows(pairs, noise, agg) -> list[dict]:
    """This run next to method.md, where the grids overlap: the x2 ratio of every estimator and
    the x2 coverage of the jackknife band."""
    look = {(r["estimator"], r["M"], r["c"]): r for r in agg}
    rows = []
    tables = [(name, "ratio_x2", REFERENCE[name]) for name in ESTIMATORS]
    tables.append((JACKKNIFE, "coverage_x2", REFERENCE_COVERAGE))
    for name, key, table in tables:
        for c in noise:
            ref = table.get(c)
            if ref is None:
                continue
            row = {"estimator": name, "c": c}
            for M in pairs:
                if M in ref:
                    r = look.get((name, M, c))
                    row[f"M={M:g} run"] = None if r is None else r[key]
                    row[f"M={M:g} ref"] = ref[M]
            rows.append(row)
    return rows


# =================================================================================================
# figures
# =================================================================================================
def _figure_case(pairs, noise) -> tuple[int, float]:
    M = min(pairs, key=lambda m: (abs(math.log(m / FIGURE_CASE[0])), -m))
    c = min(noise, key=lambda v: (abs(v - FIGURE_CASE[1]), v))
    return M, c


_COLORS = {
    "first_order_exact": "tab:orange",
    "first_order_mean": "tab:green",
    "second_order": "tab:blue",
    "deconvolved": "tab:purple",
}
_MARKERS = {
    "first_order_exact": "s",
    "first_order_mean": "^",
    "second_order": "o",
    "deconvolved": "D",
}
_STD_KEY = {BAND: "std", JACKKNIFE: "jackknife_std"}
_NOISE_COLORS = ["tab:blue", "tab:orange", "tab:red", "tab:purple", "tab:green", "tab:brown"]


def _new_figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_error(results: Sequence[dict], M: int, c: float, k: float):
    """The paper's Fig. 3: estimated and true x2 error over the test steps (trial 0 with the
    +-k std bands of the second-order ensemble and of the deconvolved jackknife, and the mean
    over trials as in the paper)."""
    rs = sorted(
        (r for r in results if r["spec"]["n_pairs"] == M and r["spec"]["c"] == c),
        key=lambda r: r["spec"]["trial"],
    )
    fig = _new_figure((8.0, 6.8))
    axes = fig.subplots(2, 1, sharex=True)
    for ax, title, pick in (
        (axes[0], f"trial {rs[0]['spec']['trial']}", rs[:1]),
        (axes[1], f"mean over {len(rs)} trials (as in the paper)", rs),
    ):
        arr = {
            key: np.mean([r["arrays"][key][:, 1] for r in pick], axis=0)
            for key in ("true", *ESTIMATORS)
        }
        t = np.arange(1, arr["true"].size + 1)
        if len(pick) == 1:
            for band, center in BANDS.items():
                sd = pick[0]["arrays"][_STD_KEY[band]][:, 1]
                lo, hi = arr[center] - k * sd, arr[center] + k * sd
                label = f"{center.replace('_', ' ')} $\\pm{k:g}$ std" + (
                    " (jackknife)" if band == JACKKNIFE else " (ensemble)"
                )
                if band == JACKKNIFE:  # dashed edges: the two bands overlap
                    ax.plot(t, lo, "--", color=_COLORS[center], lw=1.0, label=label)
                    ax.plot(t, hi, "--", color=_COLORS[center], lw=1.0)
                else:
                    ax.fill_between(t, lo, hi, color=_COLORS[center], alpha=0.15, lw=0, label=label)
        ax.plot(t, arr["true"], "r*-", ms=6, lw=1.0, label="true error")
        for name in ESTIMATORS:
            ax.plot(
                t,
                arr[name],
                marker=_MARKERS[name],
                ms=4,
                lw=0.9,
                color=_COLORS[name],
                mfc="none",
                label=LABELS[name],
            )
        ax.axhline(0, color="0.6", lw=0.6)
        ax.set_ylabel(r"one-step error of $x_2$")
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    axes[1].set_xlabel("test step t")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, fontsize=8.5, loc="outside lower center", ncol=3)
    fig.suptitle(f"Van der Pol: estimated vs true prediction error, M = {M:g}, c = {c:g}")
    return fig


def figure_ratio(agg: Sequence[dict], pairs, noise):
    """The paper's Fig. 4: MSE(estimate - true) / MSE(true) (x2, mean over trials) against M, one
    panel per estimator, one line per noise level; method.md's reference values dotted."""
    look = {(r["estimator"], r["M"], r["c"]): r for r in agg}
    fig = _new_figure((10.0, 7.6))
    axes = fig.subplots(2, 2, sharey=True, sharex=True).ravel()
    Ms = sorted(pairs)
    for ax, name in zip(axes, ESTIMATORS, strict=True):
        for j, c in enumerate(noise):
            col = _NOISE_COLORS[j % len(_NOISE_COLORS)]
            y = [look[(name, M, c)]["ratio_x2"] for M in Ms]
            ax.plot(Ms, y, "o-", color=col, lw=1.6, label=f"c = {c:g}")
            ref = REFERENCE[name].get(c)
            if ref:
                rm = sorted(ref)
                ax.plot(rm, [ref[m] for m in rm], ":", marker="x", color=col, lw=1.0, alpha=0.8)
        ax.axhline(1.0, color="0.5", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_title(LABELS[name], fontsize=10)
        ax.grid(alpha=0.3, which="both")
    for ax in axes[2:]:
        ax.set_xlabel("M (training pairs)")
    for ax in axes[::2]:
        ax.set_ylabel(r"MSE(estimate $-$ true) / MSE(true), $x_2$")
    handles, labels = axes[0].get_legend_handles_labels()
    from matplotlib.lines import Line2D

    handles.append(Line2D([], [], ls=":", marker="x", color="0.3"))
    labels.append("method.md reference")
    axes[-1].legend(handles, labels, fontsize=8, loc="best")
    fig.suptitle(
        "Van der Pol: estimator quality against the number of training pairs (lower is better)"
    )
    return fig


# =================================================================================================
# the study
# =================================================================================================
@dataclass
class StudyConfig:
    """The grid and settings of one study run (see the module docstring)."""

    pairs: tuple[int, ...] = FULL_PAIRS
    noise: tuple[float, ...] = FULL_NOISE
    trials: int = FULL_TRIALS
    seed: int = 0
    n_test: int = 50
    n_samples: int = 32
    degree: int = 3
    chunk_pairs: int | None = None
    coverage_k: float = 2.0
    n_blocks: int = 20
    figures: bool = True
    extra: dict = field(default_factory=dict)

    def validate(self) -> None:
        """Raise :class:`StudyUsageError` on an invalid grid or setting."""
        if not self.pairs:
            raise StudyUsageError("--pairs: give at least one value")
        for M in self.pairs:
            if M < 2:
                raise StudyUsageError(f"--pairs: M must be an integer >= 2, got {M}")
        if not self.noise:
            raise StudyUsageError("--noise: give at least one value")
        for c in self.noise:
            if not (math.isfinite(c) and c > 0):
                raise StudyUsageError(f"--noise: c must be a finite number > 0, got {c:g}")
        if len(set(self.pairs)) != len(self.pairs) or len(set(self.noise)) != len(self.noise):
            raise StudyUsageError("--pairs/--noise: values must be distinct")
        if self.trials < 1:
            raise StudyUsageError(f"--trials must be >= 1, got {self.trials}")
        if self.seed < 0:
            raise StudyUsageError(f"--seed must be >= 0, got {self.seed}")
        if self.n_test < 1:
            raise StudyUsageError(f"--test-steps must be >= 1, got {self.n_test}")
        if self.n_samples < 0:
            raise StudyUsageError(f"--samples must be >= 0, got {self.n_samples}")
        if self.degree < 1:
            raise StudyUsageError(f"--degree must be >= 1, got {self.degree}")
        if self.n_blocks < 2:
            raise StudyUsageError(f"--blocks must be >= 2, got {self.n_blocks}")
        for M in self.pairs:
            if M < self.n_blocks:
                raise StudyUsageError(
                    f"--pairs: M must be >= --blocks ({self.n_blocks}), got {M}: every "
                    "jackknife block needs a pair"
                )
        if self.chunk_pairs is not None and self.chunk_pairs < max(1, self.n_blocks):
            raise StudyUsageError(
                f"--chunk-pairs must be >= --blocks ({self.n_blocks}), got {self.chunk_pairs}: "
                "each chunk splits its pairs into the jackknife blocks"
            )
        if not (math.isfinite(self.coverage_k) and self.coverage_k > 0):
            raise StudyUsageError(f"--band-k must be > 0, got {self.coverage_k}")


def trial_specs(cfg: StudyConfig) -> list[TrialSpec]:
    """The grid, M-major then c then trial."""
    return [
        TrialSpec(
            n_pairs=int(M),
            c=float(c),
            trial=t,
            seed=cfg.seed,
            n_test=cfg.n_test,
            n_samples=cfg.n_samples,
            degree=cfg.degree,
            chunk_pairs=cfg.chunk_pairs,
            coverage_k=cfg.coverage_k,
            n_blocks=cfg.n_blocks,
        )
        for M in cfg.pairs
        for c in cfg.noise
        for t in range(cfg.trials)
    ]


def _save_arrays(path: Path, results: Sequence[dict]) -> None:
    arrays = {}
    for r in results:
        sp = r["spec"]
        tag = f"M{sp['n_pairs']}_c{sp['c']:g}_t{sp['trial']}"
        for key, a in r["arrays"].items():
            arrays[f"{tag}/{key}"] = np.asarray(a)
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)  # type: ignore[arg-type]  # names, not flags
    rp.atomic_write_bytes(path, buf.getvalue())


def _write_figures(out: Path, results, agg, cfg: StudyConfig) -> dict[str, str]:
    M, c = _figure_case(cfg.pairs, cfg.noise)
    files = {"fig3": f"fig3_error_M{M:g}_c{c:g}.png", "fig4": "fig4_mse_ratio.png"}
    rp.save_figure(figure_error(results, M, c, cfg.coverage_k), out / files["fig3"])
    rp.save_figure(figure_ratio(agg, cfg.pairs, cfg.noise), out / files["fig4"])
    return files


def _reference_markdown() -> str:
    rows = []
    tables = [(LABELS[n], REFERENCE[n]) for n in ESTIMATORS]
    tables.append(("jackknife band coverage", REFERENCE_COVERAGE))
    for label, table in tables:
        row = {"estimator": label}
        for c in FULL_NOISE:
            ref = table[c]
            row[f"c={c:g}, M=2e3 / 2e4 / 2e5"] = " / ".join(f"{ref[m]:g}" for m in sorted(ref))
        rows.append(row)
    return rp.markdown_table(rows)


_HEADER = """\
- Command: `{argv}`
- Grid: {grid}; {n_test} test steps; dictionary Polynomial(degree={degree}) (Q = 20 for
  degree 3); second-order ensemble of {S} draws; jackknife of {J} blocks; seed {seed}{chunk}.
- Wall time: {seconds:.1f} s.
"""

_SETTING = """\
- Training: one trajectory of `collect_vanderpol(M)` (x(0) ~ U[-1,1]^2, u ~ U[-1,1], Ts = 0.01 s,
  RK4); noise U[0, c |x(0)|] per state (`paper_uniform(c, abs(X[0]))`) on the states; clean and
  noisy EDMDc models fitted on the same trajectory.
- Test: the true system from a random state under a random input for {n_test} steps; one-step
  predictions from the visited true states.
- True error: prediction with K(noisy) minus prediction with K(clean).
- Estimators: **first order, exact** = `delta_koopman(noisy, dX)` with the realized noise `dX`;
  **first order, mean** = `NoiseSensitivity(estimator="first_order", n_samples=0)` (the paper's
  practical form); **second order** = `NoiseSensitivity(estimator="second_order", n_samples={S})`;
  **deconvolved** = `NoiseSensitivity(noisy, noise, n_blocks={J})`, the library's default:
  K(noisy) - K_deconvolved, K_deconvolved fitted on unbiased estimates of the clean G and A.
- Bands: **second order** +- {k:g} x `prediction_std` of the first-order ensemble ({S} zero-mean
  noise draws); **jackknife** = deconvolved +- {k:g} x its block-jackknife std ({J} contiguous
  blocks of pairs, leave-one-block-out refits).
- Scores per trial: MSE = mean over test steps of (estimate - true)^2 (paper eq. mse);
  ratio = MSE / MSE(true) (1 = no better than predicting zero; lower is better). Tables show the
  mean over trials of the per-trial ratio unless stated otherwise. Band coverage = fraction of
  test steps with |true - center| <= {k:g} std; band width = rms(std) / rms(true).
- Seeds: trial (M, t) draws its trajectory and test run from
  `SeedSequence(seed, spawn_key=(M, t))`, its noise and ensemble from
  `SeedSequence(seed, spawn_key=(M, t, round(1e9 c)))`: results do not depend on execution order,
  worker count or executor, and the noise levels of one (M, t) share the clean trajectory.
"""

_CHUNK_NOTE = """\
- Chunked fitting: the clean and noisy K were accumulated chunk by chunk (`GramAccumulator`), and
  the deconvolved fit too (`DeconvolvedAccumulator`), merged in chunk order; the expansions
  still ran on the full noisy training trajectory. K_deconvolved does not depend on the chunking
  (to rounding); the jackknife does slightly: each chunk splits its own pairs into the blocks, so
  block j is the union of the j-th sub-range of every chunk instead of one contiguous range.
"""


def _character(agg, pairs, noise) -> str:
    """Facts to compare with method.md: where second order beats first order, where the
    deconvolved estimator beats second order, and M trends."""
    look = {(r["estimator"], r["M"], r["c"]): r.get("ratio_x2") for r in agg}
    med = {(r["estimator"], r["M"], r["c"]): r.get("median_ratio_x2") for r in agg}
    lines = []
    for c in noise:
        for best, other in (
            ("second_order", "first_order_mean"),
            ("second_order", "first_order_exact"),
            ("deconvolved", "second_order"),
        ):
            wins = [M for M in pairs if look[(best, M, c)] < look[(other, M, c)]]
            wins_med = [M for M in pairs if med[(best, M, c)] < med[(other, M, c)]]
            lines.append(
                f"- c = {c:g}: {best.replace('_', ' ')} below {LABELS[other]} at {len(wins)} of "
                f"{len(pairs)} M in the mean ratio, {len(wins_med)} of {len(pairs)} in the median."
            )
        if len(pairs) > 1:
            lo, hi = pairs[0], pairs[-1]
            trend = ", ".join(
                f"{n.replace('_', ' ')} {look[(n, lo, c)]:.3g} -> {look[(n, hi, c)]:.3g}"
                for n in ESTIMATORS
            )
            lines.append(f"- c = {c:g}, M = {lo:g} -> {hi:g} (mean ratio): {trend}.")
    return "\n".join(lines) + "\n"


#: issue 8's acceptance figures for the deconvolved estimator (x2, means over trials)
TARGET_RATIO = {200000: 0.01, 20000: 0.1}
TARGET_COVERAGE = (0.85, 0.99)
TARGET_MIN_PAIRS = 20000


def _per_trial(results, M, c, getter) -> np.ndarray:
    return np.array(
        [getter(r) for r in results if r["spec"]["n_pairs"] == M and r["spec"]["c"] == c],
        dtype=float,
    )


def _spread(v: np.ndarray) -> str:
    return f"per trial min {np.min(v):.3g}, median {np.median(v):.3g}, max {np.max(v):.3g}"


def checks(agg: Sequence[dict], results: Sequence[dict], pairs, noise) -> list[dict]:
    """Issue 8's acceptance figures on this run's grid (x2, means over trials; only the cells
    the grid has): the deconvolved ratio at most 0.01 at M = 2e5 and 0.1 at M = 2e4, below the
    second-order ratio and jackknife coverage in [0.85, 0.99] in every cell with M >= 2e4.
    Each row: criterion, value, pass, detail (the per-trial spread)."""
    look = {(r["estimator"], r["M"], r["c"]): r for r in agg}
    out = []

    def dec_ratio(r):
        return r["metrics"]["deconvolved"]["x2"]["ratio"]

    for M in sorted(pairs):
        for c in noise:
            row = look[("deconvolved", M, c)]
            d = row["ratio_x2"]
            mse_true = _per_trial(
                results, M, c, lambda r: r["metrics"]["deconvolved"]["x2"]["mse_true"]
            )
            if M in TARGET_RATIO:
                out.append(
                    {
                        "criterion": f"deconvolved ratio <= {TARGET_RATIO[M]:g}, M={M:g}, c={c:g}",
                        "value": d,
                        "pass": bool(d <= TARGET_RATIO[M]),
                        "detail": _spread(_per_trial(results, M, c, dec_ratio))
                        + f"; ratio of the mean MSEs {row['ratio_of_means_x2']:.3g}"
                        + f"; MSE(true) per trial {np.min(mse_true):.2g} to {np.max(mse_true):.2g}",
                    }
                )
            if M < TARGET_MIN_PAIRS:
                continue
            so = look[("second_order", M, c)]["ratio_x2"]
            rel = _per_trial(
                results, M, c, lambda r: dec_ratio(r) < r["metrics"]["second_order"]["x2"]["ratio"]
            )
            out.append(
                {
                    "criterion": f"deconvolved < second order, M={M:g}, c={c:g}",
                    "value": d / so,
                    "pass": bool(d < so),
                    "detail": f"{d:.3g} vs {so:.3g}; below in {int(rel.sum())} of {rel.size} "
                    "trials",
                }
            )
            cov = look[(JACKKNIFE, M, c)]["coverage_x2"]
            lo, hi = TARGET_COVERAGE
            covs = _per_trial(results, M, c, lambda r: r["bands"][JACKKNIFE]["x2"]["coverage"])
            out.append(
                {
                    "criterion": f"jackknife coverage in [{lo:g}, {hi:g}], M={M:g}, c={c:g}",
                    "value": cov,
                    "pass": bool(lo <= cov <= hi),
                    "detail": _spread(covs)
                    + f"; width {look[(JACKKNIFE, M, c)]['width_x2']:.3g}, calibration (median) "
                    f"{look[(JACKKNIFE, M, c)]['median_calibration_x2']:.3g}",
                }
            )
    return out


def _default_text(agg, pairs, noise, k: float) -> str:
    """Which estimator is the library's default, and why, in this run's own numbers."""
    look = {(r["estimator"], r["M"], r["c"]): r for r in agg}
    cells = [(M, c) for M in pairs for c in noise]
    wins = [
        (M, c)
        for M, c in cells
        if look[("deconvolved", M, c)]["ratio_x2"] < look[("second_order", M, c)]["ratio_x2"]
    ]
    top = max(pairs)
    dec_top = " / ".join(f"{look[('deconvolved', top, c)]['ratio_x2']:.3g}" for c in noise)
    so_top = " / ".join(f"{look[('second_order', top, c)]['ratio_x2']:.3g}" for c in noise)
    big = [(M, c) for M, c in cells if M >= min(TARGET_MIN_PAIRS, top)]

    def rng(band):
        v = [look[(band, M, c)]["coverage_x2"] for M, c in big]
        v = [x for x in v if x is not None and math.isfinite(x)]
        return f"{min(v):.2f}-{max(v):.2f}" if v else "n/a"

    lo_m = min(TARGET_MIN_PAIRS, top)
    text = (
        "`NoiseSensitivity(model, noise)` uses the **deconvolved** estimator by default (it falls "
        "back to second order, with a `DeconvolutionWarning` naming the reason, where the "
        "dictionary and noise admit no unbiased estimator). The expansions are truncated series "
        "around the noisy data: their residual errors-in-variables bias does not shrink with M, "
        "and their ensemble band describes the random part only, so it stops covering the true "
        "error as M grows. The deconvolved fit removes the bias to all orders (it is consistent) "
        "and its jackknife describes what remains, its own randomness. In this run: its mean x2 "
        f"ratio is below the second-order one in {len(wins)} of {len(cells)} cells; at M = "
        f"{top:g} it is {dec_top} against {so_top} for second order (c = "
        f"{' / '.join(f'{c:g}' for c in noise)}); at M >= {lo_m:g} its +-{k:g} std jackknife band "
        f"covers {rng(JACKKNIFE)} of the test steps (mean over trials, per cell), the "
        f"second-order ensemble band {rng(BAND)}."
    )
    if len(wins) < len(cells):
        lost = ", ".join(f"({M:g}, {c:g})" for M, c in cells if (M, c) not in wins)
        text += f" It is not below second order in the cells (M, c) = {lost}."
    return text + "\n"


def _report(cfg: StudyConfig, agg, results, figures: dict, seconds: float, argv: str) -> str:
    pairs, noise = sorted(cfg.pairs), list(cfg.noise)
    n_warn = sum(1 for r in results if r["warnings"].get("RankChangeWarning"))
    warn_cases = sorted(
        {
            (r["spec"]["n_pairs"], r["spec"]["c"])
            for r in results
            if r["warnings"].get("RankChangeWarning")
        }
    )
    dropped = [r["ranks"]["deconvolved_dropped"] for r in results]
    k = cfg.coverage_k
    grid = (
        f"M in {{{', '.join(f'{m:g}' for m in pairs)}}} x c in "
        f"{{{', '.join(f'{c:g}' for c in noise)}}} x {cfg.trials} trials"
    )
    chunk = f"; chunked fitting, {cfg.chunk_pairs} pairs per chunk" if cfg.chunk_pairs else ""
    chk = checks(agg, results, pairs, noise)
    misses = [r for r in chk if not r["pass"]]
    bands = [BAND, JACKKNIFE]
    parts = [
        "# Van der Pol parametric study (paper Sec. VI-A)\n",
        _HEADER.format(
            argv=argv,
            grid=grid,
            n_test=cfg.n_test,
            degree=cfg.degree,
            S=cfg.n_samples,
            J=cfg.n_blocks,
            seed=cfg.seed,
            chunk=chunk,
            seconds=seconds,
        ),
        "## The default estimator\n",
        _default_text(agg, pairs, noise, k),
        "## Setting\n",
        _SETTING.format(n_test=cfg.n_test, S=cfg.n_samples, J=cfg.n_blocks, k=k),
        _CHUNK_NOTE if cfg.chunk_pairs else "",
        "## Comparison with method.md, in character\n",
        _character(agg, pairs, noise),
        "## MSE ratio of the x2 one-step error (mean over trials)\n",
        rp.markdown_table(_pivot(agg, "ratio_x2", ESTIMATORS, pairs, noise)),
        "\n### Compared with method.md (run / reference, where the grids overlap)\n",
        rp.markdown_table(_reference_rows(pairs, noise, agg)),
        "\nThe method.md reference tables (the expansions, and method.md's last table for the "
        "deconvolved estimator and its jackknife coverage), verbatim:\n",
        _reference_markdown(),
        "\n### Other aggregates of the x2 ratio\n",
        "Median over trials:\n",
        rp.markdown_table(_pivot(agg, "median_ratio_x2", ESTIMATORS, pairs, noise)),
        "\nRatio of the mean MSE to the mean MSE(true) over trials:\n",
        rp.markdown_table(_pivot(agg, "ratio_of_means_x2", ESTIMATORS, pairs, noise)),
        "\nMean MSE over trials (the paper's averaged eq. mse, x2):\n",
        rp.markdown_table(_pivot(agg, "mse_x2", ESTIMATORS, pairs, noise)),
        "\nMean MSE(true), i.e. the size of the true x2 error:\n",
        rp.markdown_table(
            [
                r | {"estimator": "true error"}
                for r in _pivot(agg, "mse_true_x2", ESTIMATORS[:1], pairs, noise)
            ]
        ),
        "\n## x1 one-step error: MSE ratio (mean over trials)\n",
        rp.markdown_table(_pivot(agg, "ratio_x1", ESTIMATORS, pairs, noise)),
        f"\n## Error bands (+- {k:g} std)\n",
        "`second_order_band`: the second-order estimate +- k x the first-order ensemble's std; "
        "`jackknife_band`: the deconvolved estimate +- k x its block-jackknife std. Coverage of "
        "the true x2 error (the target is near 0.95 for k = 2):\n",
        rp.markdown_table(_pivot(agg, "coverage_x2", bands, pairs, noise)),
        "\nWidth rms(std) / rms(true), x2:\n",
        rp.markdown_table(_pivot(agg, "width_x2", bands, pairs, noise)),
        "\nCalibration rms(true - center) / rms(std), x2, median over trials (1 = calibrated; "
        "above 1 the band is too narrow, below 1 too wide):\n",
        rp.markdown_table(_pivot(agg, "median_calibration_x2", bands, pairs, noise)),
        "\nCoverage of the true x1 error:\n",
        rp.markdown_table(_pivot(agg, "coverage_x1", bands, pairs, noise)),
        "\n## Checks (issue 8's acceptance figures, x2, means over trials)\n",
        rp.markdown_table(chk, ["criterion", "value", "pass", "detail"])
        if chk
        else "None of the checked cells (M = 2e4, 2e5) is in this grid.\n",
    ]
    if misses:
        parts.append(
            f"\n{len(misses)} of {len(chk)} checks missed; the per-trial spread next to each "
            "shows whether a mean is carried by one trial. Nothing was tuned to the seeds.\n"
        )
    if figures:
        parts += [
            "\n## Figures\n",
            f"![Fig. 3: estimated and true error]({figures['fig3']})\n",
            f"\n![Fig. 4: MSE ratio against M]({figures['fig4']})\n",
        ]
    parts += [
        "\n## Warnings\n",
        f"{n_warn} of {len(results)} trials raised `RankChangeWarning` (the linearized G + dG "
        "has another numerical rank than G)"
        + (
            f", in the cases (M, c) = {', '.join(f'({m:g}, {c:g})' for m, c in warn_cases)}"
            if warn_cases
            else ""
        )
        + f". The deconvolved G_dec was indefinite (non-positive eigenvalues dropped) in "
        f"{sum(1 for d in dropped if d)} of {len(results)} trials"
        + (f" (at most {max(dropped)} eigenvalues)" if any(dropped) else "")
        + ".\n",
        "\n## Files\n",
        "`results.json` (written last, `complete: true`), `trials.csv` (one row per trial x "
        "estimator or band), `summary.csv` (aggregates), `arrays.npz` (per trial: test states "
        "`Xt`, inputs `Ut`, `true`, the estimates, `std` (second-order ensemble) and "
        "`jackknife_std`, keys `M{M}_c{c}_t{trial}/{name}`)"
        + (", the PNG figures" if figures else "")
        + ".\n",
    ]
    return "\n".join(p.rstrip("\n") + "\n" for p in parts)


def summary_text(agg, cfg: StudyConfig) -> str:
    """The one-screen summary: x2 ratio (mean over trials) per estimator and c against M, and the
    bands' coverage."""
    pairs, noise = sorted(cfg.pairs), list(cfg.noise)
    short = {
        "first_order_exact": "1st exact",
        "first_order_mean": "1st mean",
        "second_order": "2nd order",
        "deconvolved": "deconvolved",
        BAND: f"2nd +-{cfg.coverage_k:g}sd cover",
        JACKKNIFE: f"jackknife +-{cfg.coverage_k:g}sd cover",
    }
    rows = _pivot(agg, "ratio_x2", ESTIMATORS, pairs, noise) + _pivot(
        agg, "coverage_x2", list(BANDS), pairs, noise
    )
    for r in rows:
        r["estimator"] = short[r["estimator"]]
    return (
        "MSE(est - true) / MSE(true), x2 one-step error, mean over trials (bands: coverage)\n"
        + rp.text_table(rows)
    )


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
    (out / "results.json").unlink(missing_ok=True)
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
    rp.atomic_write_text(out / "report.md", _report(cfg, agg, results, figures, seconds, argv))
    doc = {
        "study": "vdp",
        "config": {k: v for k, v in asdict(cfg).items() if k != "extra"},
        "executor": "dask"
        if client is not None
        else ("processes" if workers > 1 else "in-process"),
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


# =================================================================================================
# command line
# =================================================================================================
_NUM = re.compile(r"^[+-]?(\d+(\.\d*)?|\.\d+)([eE][+-]?\d+)?$")


def parse_list(text: str, kind: type, option: str) -> tuple:
    """``"2000,1e4,2e4"`` -> ``(2000, 10000, 20000)`` (``kind`` int: must be whole numbers)."""
    items = [s.strip() for s in str(text).split(",")]
    if not items or any(not _NUM.match(s) for s in items):
        raise StudyUsageError(
            f"{option}: cannot parse {text!r} as a comma-separated list of numbers"
        )
    vals = [float(s) for s in items]
    if kind is int:
        if any(v != int(v) for v in vals):
            raise StudyUsageError(f"{option}: values must be whole numbers, got {text!r}")
        return tuple(int(v) for v in vals)
    return tuple(vals)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``koopfast study vdp``."""
    parser.add_argument("--out", required=True, help="output folder (created if needed)")
    parser.add_argument(
        "--pairs", help="training pairs M, comma-separated (default 2000,10000,20000,200000)"
    )
    parser.add_argument("--noise", help="noise levels c, comma-separated (default 0.1,0.2,0.4)")
    parser.add_argument("--trials", type=int, help="trials per (M, c) (default 5)")
    parser.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    parser.add_argument(
        "--workers",
        type=int,
        default=min(2, os.cpu_count() or 1),
        help="local worker processes, 1 = in-process (default min(2, cpu count))",
    )
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on the Dask cluster of this scheduler (e.g. tcp://127.0.0.1:8786)",
    )
    parser.add_argument(
        "--connect-timeout",
        type=float,
        default=10.0,
        help="seconds to wait for the Dask scheduler (default 10)",
    )
    parser.add_argument(
        "--chunk-pairs",
        type=int,
        metavar="N",
        help="fit K from chunks of N pairs accumulated separately and merged",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="small grid for smoke runs (M 500,2000; c 0.1,0.4; 2 trials)",
    )
    parser.add_argument("--test-steps", type=int, default=50, help="test steps (default 50)")
    parser.add_argument(
        "--samples", type=int, default=32, help="second-order ensemble draws (default 32)"
    )
    parser.add_argument(
        "--blocks",
        type=int,
        default=20,
        help="jackknife blocks of the deconvolved estimator's band (default 20)",
    )
    parser.add_argument(
        "--band-k", type=float, default=2.0, help="band half-width in std (default 2)"
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> StudyConfig:
    """Resolve defaults (explicit option > --quick > full grid) and validate."""
    pairs = (
        parse_list(args.pairs, int, "--pairs")
        if args.pairs
        else (QUICK_PAIRS if args.quick else FULL_PAIRS)
    )
    noise = (
        parse_list(args.noise, float, "--noise")
        if args.noise
        else (QUICK_NOISE if args.quick else FULL_NOISE)
    )
    trials = (
        args.trials if args.trials is not None else (QUICK_TRIALS if args.quick else FULL_TRIALS)
    )
    cfg = StudyConfig(
        pairs=tuple(pairs),
        noise=tuple(noise),
        trials=trials,
        seed=args.seed,
        n_test=args.test_steps,
        n_samples=args.samples,
        chunk_pairs=args.chunk_pairs,
        coverage_k=args.band_k,
        n_blocks=args.blocks,
        figures=not args.no_figures,
    )
    cfg.validate()
    if args.workers < 1:
        raise StudyUsageError(f"--workers must be >= 1, got {args.workers}")
    if cfg.figures:
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise StudyUsageError(
                "the figures need matplotlib: pip install 'koopfast[report]' (or pass --no-figures)"
            ) from None
    return cfg


_ADDRESS = re.compile(r"^(tcp|tls|inproc|ucx|ws|wss)://\S+$|^[A-Za-z0-9_.\-\[\]:]+:\d+$")


def connect_scheduler(address: str, timeout: float = 10.0):
    """A ``dask.distributed.Client`` for ``address``; :class:`StudyUsageError` if dask is not
    installed, the address is malformed or the scheduler does not answer within ``timeout``."""
    if not _ADDRESS.match(address):
        raise StudyUsageError(
            f"--scheduler: {address!r} is not a scheduler address like tcp://HOST:PORT"
        )
    try:
        from distributed import Client
    except ImportError:
        raise StudyUsageError("--scheduler needs Dask: pip install 'koopfast[dask]'") from None
    try:
        return Client(address, timeout=f"{timeout}s")
    except Exception as e:  # OSError, TimeoutError, ValueError from the comm layer
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise StudyUsageError(f"--scheduler: cannot connect to {address}: {msg}") from None


def main(args: argparse.Namespace) -> int:
    """Run ``koopfast study vdp`` with parsed ``args``; 0 on success. Bad input raises
    :class:`StudyUsageError` before any work."""
    cfg = config_from_args(args)
    try:
        out = rp.ensure_writable_dir(args.out)
    except OSError as e:
        raise StudyUsageError(f"--out: {e}") from None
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


if __name__ == "__main__":  # pragma: no cover
    from ..cli import main as _cli_main

    sys.exit(_cli_main(["study", "vdp", *sys.argv[1:]]))
