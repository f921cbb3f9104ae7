"""One trial of the Van der Pol study: its data, fits, estimators and scores (see the package
docstring for the protocol), the chunked fits, and a trial's Dask graph."""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from ...deconvolution import DeconvolvedAccumulator, DeconvolvedEDMDc
from ...dictionary import Polynomial
from ...edmd import EDMDc, GramAccumulator
from ...noise import GaussianNoise, UniformNoise, add_noise, paper_uniform
from ...noise_estimate import estimate_noise
from ...sensitivity import NoiseSensitivity, delta_koopman
from ...systems import collect_vanderpol
from ..executors import task_seed

if TYPE_CHECKING:
    from .config import StudyConfig

__all__ = [
    "BAND",
    "BANDS",
    "DEFAULT",
    "ESTIMATED",
    "ESTIMATED_BAND",
    "ESTIMATORS",
    "MISSPECIFIED",
    "FITS",
    "JACKKNIFE",
    "LABELS",
    "STATES",
    "TrialData",
    "TrialSpec",
    "accumulate_chunk",
    "band_scores",
    "chunk_bounds",
    "dask_submit",
    "finish_trial",
    "make_data",
    "noise_key",
    "run_trial",
]

#: point estimators of the true error, in report order
ESTIMATORS = ("first_order_exact", "first_order_mean", "second_order", "deconvolved")
#: the deconvolved estimate with the noise estimated from the noisy training data
#: (``estimate_noise``, issue 14): with the true noise mean given, and with zero mean assumed
#: (``NoiseSensitivity(noisy, "estimate")``, whose band holds the estimate's own standard error
#: as ``noise_tolerance``)
ESTIMATED = ("deconvolved_estimated_mean", "deconvolved_estimated")
BAND = "second_order_band"
JACKKNIFE = "jackknife_band"
ESTIMATED_BAND = "estimated_band"
#: error bands: name -> the estimator at their center
BANDS = {BAND: "second_order", JACKKNIFE: "deconvolved", ESTIMATED_BAND: "deconvolved_estimated"}
#: the estimator ``NoiseSensitivity(model, noise)`` uses by default
DEFAULT = "deconvolved"
LABELS = {
    "first_order_exact": "first order, exact noise realization",
    "first_order_mean": "first order, noise mean only",
    "second_order": "second order, noise mean and variance",
    "deconvolved": "deconvolved (library default)",
    BAND: "second order +- k std band (first-order ensemble)",
    JACKKNIFE: "deconvolved +- k std band (block jackknife)",
    "deconvolved_estimated_mean": "deconvolved, estimated noise, mean given",
    "deconvolved_estimated": "deconvolved, estimated noise, zero mean assumed",
    ESTIMATED_BAND: "deconvolved (estimated noise) +- k std band",
}
#: the misspecified noise models of the misspecification table (issue 14), given to
#: ``NoiseSensitivity`` in place of the true ``U[0, c |x0|]``: name -> (the true noise -> the
#: model given)
MISSPECIFIED = {
    **{
        f"amplitude {p:+d} %": (lambda f: lambda n: UniformNoise(n.low * f, n.high * f))(
            1 + p / 100
        )
        for p in (-20, -10, -5, 5, 10, 20)
    },
    "gaussian, true mean and variance": lambda n: GaussianNoise(
        n.mean, np.sqrt(np.diag(n.covariance))
    ),
    "uniform, zero mean": lambda n: UniformNoise(n.low - n.mean, n.high - n.mean),
}
#: the relative noise-scale uncertainty of the table's "with tolerance" columns
MISSPECIFICATION_TOLERANCE = 0.1
STATES = ("x1", "x2")


@dataclass(frozen=True)
class TrialSpec:
    """One trial: its cell and index under the study's settings (it pickles; the trial is a pure
    function of it). The settings are the study's own :class:`StudyConfig`, not a copy of its
    fields.

    Parameters
    ----------
    config : StudyConfig, the study's settings (``seed``, ``n_test``, ``n_samples``, ``degree``,
        ``chunk_pairs``, ``coverage_k``, ``n_blocks``; the grid fields are not read)
    n_pairs : int, ``M``
    c : float, noise level
    trial : int, trial index
    misspecification : bool, also score the misspecified noise models (:data:`MISSPECIFIED`)
    """

    config: StudyConfig
    n_pairs: int
    c: float
    trial: int
    misspecification: bool = False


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


def noise_key(c: float) -> int:
    """The noise level's part of a trial's seed key: ``round(1e9 c)``."""
    return int(round(float(c) * 1e9))


def make_data(spec: TrialSpec) -> TrialData:
    """Simulate the trial's training trajectory and test run and draw its noise (seeded by the
    spec alone)."""
    traj_ss, test_ss = task_seed(spec.config.seed, spec.n_pairs, spec.trial).spawn(2)
    noise_ss, ens_ss = task_seed(
        spec.config.seed, spec.n_pairs, spec.trial, noise_key(spec.c)
    ).spawn(2)
    X, U = collect_vanderpol(spec.n_pairs, np.random.default_rng(traj_ss))
    Xt, Ut = collect_vanderpol(spec.config.n_test, np.random.default_rng(test_ss))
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


def _template(spec: TrialSpec) -> EDMDc:
    return EDMDc(dictionary=Polynomial(degree=spec.config.degree))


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
    return DeconvolvedEDMDc(_template(spec).dictionary, noise, n_blocks=spec.config.n_blocks)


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
    if spec.config.chunk_pairs is None:
        raise ValueError("accumulate_chunk needs a spec with chunk_pairs")
    start, stop = chunk_bounds(spec.n_pairs, spec.config.chunk_pairs)[k]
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


def _deconvolved(spec, data, noisy, xt, ut, accs) -> tuple[np.ndarray, np.ndarray, int]:
    """The deconvolved estimate at the test points, its jackknife std and the number of
    non-positive eigenvalues of ``G_dec`` dropped."""
    if accs is None:
        s = NoiseSensitivity(
            noisy, data.noise, n_blocks=spec.config.n_blocks
        )  # the library default
        if s.estimator_ != DEFAULT:
            raise RuntimeError(f"NoiseSensitivity used {s.estimator_}: {s.fallback_reason_}")
        return s.prediction_error(xt, ut), s.prediction_std(xt, ut), s.n_dropped_
    dec = _merge(spec, "deconvolved", accs, data)
    s = NoiseSensitivity(noisy, data.noise, deconvolved=dec)
    return s.prediction_error(xt, ut), s.prediction_std(xt, ut), s.n_dropped_


def _estimated(spec, data, noisy, xt, ut) -> tuple[dict, np.ndarray, dict]:
    """The deconvolved estimates with the noise estimated from the noisy training data (always
    from the full trajectory, also in chunked trials), the zero-mean one's band, and the noise
    estimate's figures."""
    given_mean = estimate_noise(data.Xn, data.U, mean=data.noise.mean)
    s_mean = NoiseSensitivity(noisy, given_mean, n_blocks=spec.config.n_blocks, noise_tolerance=0.0)
    s = NoiseSensitivity(noisy, "estimate", n_blocks=spec.config.n_blocks)
    est = {
        "deconvolved_estimated_mean": s_mean.prediction_error(xt, ut),
        "deconvolved_estimated": s.prediction_error(xt, ut),
    }
    e = s.noise_
    info = {
        "variance_ratio": (e.variance / np.diag(data.noise.covariance)).tolist(),
        "relative_std_error": e.relative_std_error,
        "discrepancy": e.discrepancy.tolist(),
        "white": e.white.tolist(),
    }
    return est, s.prediction_std(xt, ut), info


def _misspecified(spec, data, noisy, xt, ut, true) -> dict:
    """Per misspecified noise model, without and with ``noise_tolerance``: the x2 ratio and the
    band's x1/x2 coverage."""
    out = {}
    for name, make in MISSPECIFIED.items():
        given = make(data.noise)
        base = NoiseSensitivity(noisy, given, n_blocks=spec.config.n_blocks)
        wide = base.with_noise_tolerance(MISSPECIFICATION_TOLERANCE)
        row = {}
        for tag, s in (("without", base), ("with", wide)):
            e, sd = s.prediction_error(xt, ut), s.prediction_std(xt, ut)
            row[tag] = {
                "ratio": _scores(e, true),
                "band": band_scores(e, sd, true, spec.config.coverage_k),
            }
        out[name] = row
    return out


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
            n_samples=spec.config.n_samples,
            random_state=data.ensemble_seed,
        )
        est["second_order"] = s2.prediction_error(xt, ut)
        std = s2.prediction_std(xt, ut)
        est["deconvolved"], jk_std, dropped = _deconvolved(
            spec, data, noisy, xt, ut, deconvolved_accs
        )
        estimated, est_std, noise_info = _estimated(spec, data, noisy, xt, ut)
        est |= estimated
        misspecified = (
            _misspecified(spec, data, noisy, xt, ut, true) if spec.misspecification else None
        )
    counts: dict[str, int] = {}
    for w in caught:
        counts[w.category.__name__] = counts.get(w.category.__name__, 0) + 1
    return {
        # The cell; the settings are written once, in the results' "config".
        "spec": {f.name: getattr(spec, f.name) for f in fields(spec) if f.name != "config"},
        "metrics": {name: _scores(e, true) for name, e in est.items()},
        "bands": {
            BAND: band_scores(est["second_order"], std, true, spec.config.coverage_k),
            JACKKNIFE: band_scores(est["deconvolved"], jk_std, true, spec.config.coverage_k),
            ESTIMATED_BAND: band_scores(
                est["deconvolved_estimated"], est_std, true, spec.config.coverage_k
            ),
        },
        "noise_estimate": noise_info,
        "misspecified": misspecified,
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
            "estimated_std": est_std,
        },
    }


def run_trial(spec: TrialSpec) -> dict:
    """One whole trial in this process (chunks, if any, accumulated here in order)."""
    t0 = time.perf_counter()
    data = make_data(spec)
    accs: tuple = (None, None)
    if spec.config.chunk_pairs is not None:
        n = len(chunk_bounds(spec.n_pairs, spec.config.chunk_pairs))
        accs = tuple([accumulate_chunk(data, w, k, spec) for k in range(n)] for w in FITS)
    res = finish_trial(spec, data, *accs)
    res["seconds"] = time.perf_counter() - t0
    return res


def dask_submit(client, spec: TrialSpec):
    """The trial as a Dask graph: one task for an unchunked trial; with chunks, the data, one
    task per chunk and fit (merged in chunk order in the last task), and the last task."""
    if spec.config.chunk_pairs is None:
        return client.submit(run_trial, spec, pure=False)
    data = client.submit(make_data, spec, pure=False)
    n = len(chunk_bounds(spec.n_pairs, spec.config.chunk_pairs))
    accs = [
        [client.submit(accumulate_chunk, data, w, k, spec, pure=False) for k in range(n)]
        for w in FITS
    ]
    return client.submit(finish_trial, spec, data, *accs, pure=False)
