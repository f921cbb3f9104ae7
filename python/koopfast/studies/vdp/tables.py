"""The Van der Pol study's tables: one row per trial and estimator, aggregates over trials,
pivots for the report, method.md's reference values beside this run's, and issue 8's checks."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

from .trials import BANDS, ESTIMATED, ESTIMATORS, JACKKNIFE, MISSPECIFIED, STATES

__all__ = [
    "REFERENCE",
    "REFERENCE_COVERAGE",
    "aggregate",
    "checks",
    "misspecification_rows",
    "noise_estimate_rows",
    "pivot",
    "reference_rows",
    "trial_rows",
]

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


def trial_rows(results: Sequence[dict]) -> list[dict]:
    """One row per trial x estimator (the band is its own estimator row)."""
    rows = []
    for r in results:
        sp = r["spec"]
        base = {"M": sp["n_pairs"], "c": sp["c"], "trial": sp["trial"]}
        warn = sum(r["warnings"].values())
        for name in (*ESTIMATORS, *ESTIMATED):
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
        for name in (*ESTIMATORS, *ESTIMATED):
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


def noise_estimate_rows(results: Sequence[dict]) -> list[dict]:
    """Per (M, c): the estimated / true noise variance of x1 and x2 (mean, min and max over
    trials) and the share of trials whose white-noise diagnostic passed."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        groups.setdefault((r["spec"]["n_pairs"], r["spec"]["c"]), []).append(r)
    rows = []
    for (M, c), rs in sorted(groups.items()):
        row: dict[str, Any] = {"M": M, "c": repr(float(c)), "trials": len(rs)}
        ratios = np.array([r["noise_estimate"]["variance_ratio"] for r in rs], dtype=float)
        for i, s in enumerate(STATES):
            row[f"var ratio {s} mean"] = float(ratios[:, i].mean())
            row[f"{s} min"] = float(ratios[:, i].min())
            row[f"{s} max"] = float(ratios[:, i].max())
        row["rel. std error"] = float(
            np.mean([r["noise_estimate"]["relative_std_error"] for r in rs])
        )
        row["white"] = float(np.mean([all(r["noise_estimate"]["white"]) for r in rs]))
        rows.append(row)
    return rows


def misspecification_rows(results: Sequence[dict]) -> list[dict]:
    """Per (M, c) with the misspecification run and per misspecified noise model: the x2 ratio
    and the x1/x2 band coverage without and with ``noise_tolerance``, means over trials (with
    the x2 coverage's min and max)."""
    groups: dict[tuple, list[dict]] = {}
    for r in results:
        if r.get("misspecified"):
            groups.setdefault((r["spec"]["n_pairs"], r["spec"]["c"]), []).append(r)
    rows = []
    for (M, c), rs in sorted(groups.items()):
        for name in MISSPECIFIED:
            row: dict[str, Any] = {"M": M, "c": repr(float(c)), "noise given": name}
            for tag in ("without", "with"):
                got = [r["misspecified"][name][tag] for r in rs]
                cov2 = [g["band"]["x2"]["coverage"] for g in got]
                row[f"ratio x2 {tag}"] = _nanmean([g["ratio"]["x2"]["ratio"] for g in got])
                row[f"coverage x1 {tag}"] = _nanmean([g["band"]["x1"]["coverage"] for g in got])
                row[f"coverage x2 {tag}"] = _nanmean(cov2)
                row[f"x2 min-max {tag}"] = f"{np.min(cov2):.2f}-{np.max(cov2):.2f}"
            rows.append(row)
    return rows


def pivot(agg: Sequence[dict], key: str, estimators: Sequence[str], pairs, noise) -> list[dict]:
    """Rows (estimator, c), columns M (for display: c as its exact ``repr``, columns named by the
    exact M, so that grid values that print alike stay apart)."""
    look = {(r["estimator"], r["M"], r["c"]): r for r in agg}
    out = []
    for name in estimators:
        for c in noise:
            row: dict[str, Any] = {"estimator": name, "c": repr(float(c))}
            for M in pairs:
                r = look.get((name, M, c))
                row[f"M={M}"] = None if r is None else r.get(key)
            out.append(row)
    return out


def reference_rows(pairs, noise, agg) -> list[dict]:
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
            row: dict[str, Any] = {"estimator": name, "c": repr(float(c))}
            for M in pairs:
                if M in ref:
                    r = look.get((name, M, c))
                    row[f"M={M} run"] = None if r is None else r[key]
                    row[f"M={M} ref"] = ref[M]
            rows.append(row)
    return rows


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
                        "criterion": f"deconvolved ratio <= {TARGET_RATIO[M]:g}, M={M:g}, c={c!r}",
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
                    "criterion": f"deconvolved < second order, M={M:g}, c={c!r}",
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
                    "criterion": f"jackknife coverage in [{lo:g}, {hi:g}], M={M:g}, c={c!r}",
                    "value": cov,
                    "pass": bool(lo <= cov <= hi),
                    "detail": _spread(covs)
                    + f"; width {look[(JACKKNIFE, M, c)]['width_x2']:.3g}, calibration (median) "
                    f"{look[(JACKKNIFE, M, c)]['median_calibration_x2']:.3g}",
                }
            )
    return out
