"""The Van der Pol study's report text: ``report.md`` and the one-screen summary."""

from __future__ import annotations

import math

from .. import report as rp
from .config import FULL_NOISE, StudyConfig
from .tables import (
    REFERENCE,
    REFERENCE_COVERAGE,
    TARGET_MIN_PAIRS,
    checks,
    misspecification_rows,
    noise_estimate_rows,
    pivot,
    reference_rows,
)
from .trials import (
    BAND,
    BANDS,
    ESTIMATED,
    ESTIMATED_BAND,
    ESTIMATORS,
    JACKKNIFE,
    LABELS,
    MISSPECIFICATION_TOLERANCE,
)

__all__ = ["report_markdown", "summary_text"]


def _reference_markdown() -> str:
    rows = []
    tables = [(LABELS[n], REFERENCE[n]) for n in ESTIMATORS]
    tables.append(("jackknife band coverage", REFERENCE_COVERAGE))
    for label, table in tables:
        row = {"estimator": label}
        for c in FULL_NOISE:
            ref = table[c]
            row[f"c={c!r}, M=2e3 / 2e4 / 2e5"] = " / ".join(f"{ref[m]:g}" for m in sorted(ref))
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
                f"- c = {c!r}: {best.replace('_', ' ')} below {LABELS[other]} at {len(wins)} of "
                f"{len(pairs)} M in the mean ratio, {len(wins_med)} of {len(pairs)} in the median."
            )
        if len(pairs) > 1:
            lo, hi = pairs[0], pairs[-1]
            trend = ", ".join(
                f"{n.replace('_', ' ')} {look[(n, lo, c)]:.3g} -> {look[(n, hi, c)]:.3g}"
                for n in ESTIMATORS
            )
            lines.append(f"- c = {c!r}, M = {lo:g} -> {hi:g} (mean ratio): {trend}.")
    return "\n".join(lines) + "\n"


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
        f"{' / '.join(f'{c!r}' for c in noise)}); at M >= {lo_m:g} its +-{k:g} std jackknife band "
        f"covers {rng(JACKKNIFE)} of the test steps (mean over trials, per cell), the "
        f"second-order ensemble band {rng(BAND)}."
    )
    if len(wins) < len(cells):
        lost = ", ".join(f"({M:g}, {c!r})" for M, c in cells if (M, c) not in wins)
        text += f" It is not below second order in the cells (M, c) = {lost}."
    return text + "\n"


def report_markdown(
    cfg: StudyConfig, agg, results, figures: dict, seconds: float, argv: str
) -> str:
    """The text of ``report.md``; ``figures`` maps "fig3", "fig4" to file names (empty: none)."""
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
        f"{{{', '.join(f'{c!r}' for c in noise)}}} x {cfg.trials} trials"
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
        rp.markdown_table(pivot(agg, "ratio_x2", ESTIMATORS, pairs, noise)),
        "\n### Compared with method.md (run / reference, where the grids overlap)\n",
        rp.markdown_table(reference_rows(pairs, noise, agg)),
        "\nThe method.md reference tables (the expansions, and method.md's last table for the "
        "deconvolved estimator and its jackknife coverage), verbatim:\n",
        _reference_markdown(),
        "\n### Other aggregates of the x2 ratio\n",
        "Median over trials:\n",
        rp.markdown_table(pivot(agg, "median_ratio_x2", ESTIMATORS, pairs, noise)),
        "\nRatio of the mean MSE to the mean MSE(true) over trials:\n",
        rp.markdown_table(pivot(agg, "ratio_of_means_x2", ESTIMATORS, pairs, noise)),
        "\nMean MSE over trials (the paper's averaged eq. mse, x2):\n",
        rp.markdown_table(pivot(agg, "mse_x2", ESTIMATORS, pairs, noise)),
        "\nMean MSE(true), i.e. the size of the true x2 error:\n",
        rp.markdown_table(
            [
                r | {"estimator": "true error"}
                for r in pivot(agg, "mse_true_x2", ESTIMATORS[:1], pairs, noise)
            ]
        ),
        "\n## x1 one-step error: MSE ratio (mean over trials)\n",
        rp.markdown_table(pivot(agg, "ratio_x1", ESTIMATORS, pairs, noise)),
        f"\n## Error bands (+- {k:g} std)\n",
        "`second_order_band`: the second-order estimate +- k x the first-order ensemble's std; "
        "`jackknife_band`: the deconvolved estimate +- k x its block-jackknife std. Coverage of "
        "the true x2 error (the target is near 0.95 for k = 2):\n",
        rp.markdown_table(pivot(agg, "coverage_x2", bands, pairs, noise)),
        "\nWidth rms(std) / rms(true), x2:\n",
        rp.markdown_table(pivot(agg, "width_x2", bands, pairs, noise)),
        "\nCalibration rms(true - center) / rms(std), x2, median over trials (1 = calibrated; "
        "above 1 the band is too narrow, below 1 too wide):\n",
        rp.markdown_table(pivot(agg, "median_calibration_x2", bands, pairs, noise)),
        "\nCoverage of the true x1 error:\n",
        rp.markdown_table(pivot(agg, "coverage_x1", bands, pairs, noise)),
        "\n## Noise you don't have to know (issue 14)\n",
        "The deconvolved estimate with the noise estimated from the noisy training data "
        "(`estimate_noise`: third differences regressed on the inputs' lags; Gaussian shape): "
        "`deconvolved_estimated_mean` with the true noise mean given, `deconvolved_estimated` "
        'with zero mean assumed (`NoiseSensitivity(noisy, "estimate")`, the mean is not '
        "identifiable from the data). x2 ratio (mean over trials), beside the known noise:\n",
        rp.markdown_table(pivot(agg, "ratio_x2", ("deconvolved", *ESTIMATED), pairs, noise)),
        "\nx1 ratio:\n",
        rp.markdown_table(pivot(agg, "ratio_x1", ("deconvolved", *ESTIMATED), pairs, noise)),
        "\nEstimated / true noise variance (mean, min and max over trials), the std's "
        "relative standard error and the share of trials passing the white-noise diagnostic:\n",
        rp.markdown_table(noise_estimate_rows(results)),
        f"\nCoverage (+- {k:g} std) of the true x2 error by `estimated_band` (the "
        "jackknife with the estimate's own standard error as `noise_tolerance`):\n",
        rp.markdown_table(pivot(agg, "coverage_x2", [ESTIMATED_BAND], pairs, noise)),
        _misspecification_text(results, k),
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
            f", in the cases (M, c) = {', '.join(f'({m:g}, {c!r})' for m, c in warn_cases)}"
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
        "`jackknife_std`, keys `M{M}_c{c}_t{trial}/{name}` with c exact)"
        + (", the PNG figures" if figures else "")
        + ".\n",
    ]
    return "\n".join(p.rstrip("\n") + "\n" for p in parts)


def _misspecification_text(results, k: float) -> str:
    rows = misspecification_rows(results)
    if not rows:
        return "\nNo misspecification run in this grid (`--misspecification`).\n"
    return (
        "\n### Misspecified noise, without and with `noise_tolerance = "
        f"{MISSPECIFICATION_TOLERANCE:g}`\n"
        "The deconvolved estimate given a wrong noise model in place of the true "
        f"U[0, c |x0|]: x2 ratio and coverage (+- {k:g} std) of the true error (means over "
        "trials; the x2 coverage's min-max over trials):\n" + rp.markdown_table(rows)
    )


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
        "deconvolved_estimated_mean": "dec., est. noise+mean",
        "deconvolved_estimated": "dec., est. noise",
        ESTIMATED_BAND: f"est. noise +-{cfg.coverage_k:g}sd cover",
    }
    rows = pivot(agg, "ratio_x2", (*ESTIMATORS, *ESTIMATED), pairs, noise) + pivot(
        agg, "coverage_x2", list(BANDS), pairs, noise
    )
    for r in rows:
        r["estimator"] = short[r["estimator"]]
    return (
        "MSE(est - true) / MSE(true), x2 one-step error, mean over trials (bands: coverage)\n"
        + rp.text_table(rows)
    )
