"""The Van der Pol study's figures: the paper's Fig. 3 (estimated and true error over the test
steps, with both bands) and Fig. 4 (MSE ratio against M), with every estimator."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from ..figures import new_figure
from .tables import REFERENCE
from .trials import BAND, BANDS, ESTIMATORS, JACKKNIFE, LABELS

__all__ = ["FIGURE_CASE", "figure_case", "figure_error", "figure_ratio"]

#: (M, c) of the paper's Fig. 3; the nearest case of the grid is drawn
FIGURE_CASE = (20000, 0.2)


def figure_case(pairs, noise) -> tuple[int, float]:
    """The grid's (M, c) nearest to :data:`FIGURE_CASE` (M on a log scale)."""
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


def figure_error(results: Sequence[dict], M: int, c: float, k: float):
    """The paper's Fig. 3: estimated and true x2 error over the test steps (trial 0 with the
    +-k std bands of the second-order ensemble and of the deconvolved jackknife, and the mean
    over trials as in the paper)."""
    rs = sorted(
        (r for r in results if r["spec"]["n_pairs"] == M and r["spec"]["c"] == c),
        key=lambda r: r["spec"]["trial"],
    )
    fig = new_figure((8.0, 6.8))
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
            for band, key in _STD_KEY.items():  # Fig. 3's bands (not the estimated noise's)
                center = BANDS[band]
                sd = pick[0]["arrays"][key][:, 1]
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
    fig.suptitle(f"Van der Pol: estimated vs true prediction error, M = {M:g}, c = {c!r}")
    return fig


def figure_ratio(agg: Sequence[dict], pairs, noise):
    """The paper's Fig. 4: MSE(estimate - true) / MSE(true) (x2, mean over trials) against M, one
    panel per estimator, one line per noise level; method.md's reference values dotted."""
    look = {(r["estimator"], r["M"], r["c"]): r for r in agg}
    fig = new_figure((10.0, 7.6))
    axes = fig.subplots(2, 2, sharey=True, sharex=True).ravel()
    Ms = sorted(pairs)
    for ax, name in zip(axes, ESTIMATORS, strict=True):
        for j, c in enumerate(noise):
            col = _NOISE_COLORS[j % len(_NOISE_COLORS)]
            y = [look[(name, M, c)]["ratio_x2"] for M in Ms]
            ax.plot(Ms, y, "o-", color=col, lw=1.6, label=f"c = {c!r}")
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
