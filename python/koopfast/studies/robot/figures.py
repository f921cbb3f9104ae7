"""The robot study's figures: the paper's Fig. 6 (input error) and Fig. 7 (trajectory error),
the paths, and the input error along one run."""

from __future__ import annotations

import numpy as np

from ...robot.reference import Reference
from ..figures import new_figure
from .tables import find_row
from .trials import INPUTS, NOISE_FREE, PROPOSED

__all__ = [
    "figure_input_error",
    "figure_input_error_series",
    "figure_paths",
    "figure_trajectory_mse",
]


_EST_COLORS = ("tab:blue", "tab:purple", "tab:cyan", "tab:olive")
_CTRL_COLORS = {
    "Kanayama": "0.55",
    "Ideal": "tab:orange",
    "Nominal": "tab:green",
    "Noisy": "tab:red",
}


def _label(row) -> str:
    return f"{row['controller']} [{row['estimator']}]" if row["estimator"] else row["controller"]


def figure_input_error(summary: dict, estimators):
    """Paper Fig. 6: MSE of the true input error and of each estimate's miss (top), and the
    explained share against the ceiling set by the random part (bottom), per noise level, with
    the standard deviation over noise draws."""
    fig = new_figure((11, 7))
    axes = fig.subplots(2, 2)
    rows, dec = summary["input_error"], summary["decomposition"]
    for col, (name, unit) in enumerate(zip(INPUTS, ("(m/s)$^2$", "(rad/s)$^2$"), strict=True)):
        ax, bx = axes[0, col], axes[1, col]
        cs = sorted({r["c"] for r in rows})
        x = np.arange(len(cs))
        w = 0.8 / (1 + len(estimators))
        first = [find_row(rows, c=c, input=name, estimator=estimators[0]) for c in cs]
        ax.bar(
            x - 0.4 + w / 2,
            [r["mse_true"] for r in first],
            w,
            yerr=[r["mse_true_std"] for r in first],
            color="0.65",
            capsize=2,
            label="MSE(true error)  (no correction)",
        )
        for i, est in enumerate(estimators):
            rs = [find_row(rows, c=c, input=name, estimator=est) for c in cs]
            ax.bar(
                x - 0.4 + (i + 1.5) * w,
                [r["mse_est_minus_true"] for r in rs],
                w,
                yerr=[r["mse_est_minus_true_std"] for r in rs],
                capsize=2,
                color=_EST_COLORS[i % len(_EST_COLORS)],
                label=f"MSE(estimated - true) [{est}]",
            )
            bx.errorbar(
                x + 0.05 * (i - (len(estimators) - 1) / 2),
                [r["explained"] for r in rs],
                yerr=[r["explained_std"] for r in rs],
                fmt="o-",
                capsize=3,
                color=_EST_COLORS[i % len(_EST_COLORS)],
                label=f"explained [{est}]",
            )
        if dec:
            ceil = [find_row(dec, c=c, input=name)["ceiling"] for c in cs]
            bx.plot(x, ceil, "k--", marker="_", ms=14, label="ceiling: systematic share")
        ax.set_xticks(x, [f"{100 * c:.0f}%" for c in cs])
        bx.set_xticks(x, [f"{100 * c:.0f}%" for c in cs])
        ax.set_yscale("log")
        ax.set_ylabel(f"MSE {unit}")
        label = "linear velocity v" if name == "v" else "angular velocity $\\omega$"
        ax.set_title(f"{label}: input error u(K$_n$) - u(K)")
        ax.legend(fontsize=7, loc="upper left")
        bx.set_xlabel("noise level c (of max |reference|)")
        bx.set_ylabel("explained share of MSE(true)")
        bx.set_ylim(min(-0.1, *(r["explained"] for r in rows if r["input"] == name)) - 0.05, 1.05)
        bx.axhline(0, color="0.8", lw=0.8)
        bx.legend(fontsize=7, loc="lower left")
    fig.suptitle("Estimated vs true input error (mean +- std over noise draws)")
    return fig


def figure_trajectory_mse(summary: dict):
    """Paper Fig. 7: trajectory MSE along x and y per controller and noise level, with the
    standard deviation over noise draws (the noise-free controllers have none)."""
    fig = new_figure((12, 4.2))
    axes = fig.subplots(1, 2)
    rows = summary["trajectory"]
    cs = sorted({r["c"] for r in rows})
    labels = list(dict.fromkeys(_label(r) for r in rows))
    w = 0.85 / len(labels)
    est_i = 0
    colors = {}
    for lab in labels:
        if lab in _CTRL_COLORS:
            colors[lab] = _CTRL_COLORS[lab]
        else:
            colors[lab] = _EST_COLORS[est_i % len(_EST_COLORS)]
            est_i += 1
    for ax, key, lab_axis in zip(axes, ("mse_x", "mse_y"), ("x", "y"), strict=True):
        x = np.arange(len(cs))
        for i, lab in enumerate(labels):
            rs = [next(r for r in rows if r["c"] == c and _label(r) == lab) for c in cs]
            err = [r["std_" + lab_axis] for r in rs]
            ax.bar(
                x + (i - (len(labels) - 1) / 2) * w,
                [r[key] for r in rs],
                w,
                yerr=err,
                capsize=2,
                label=lab,
                color=colors[lab],
            )
        ax.set_xticks(x, [f"{100 * c:.0f}%" for c in cs])
        ax.set_xlabel("noise level c (of max |reference|)")
        ax.set_ylabel(f"MSE of {lab_axis} (m$^2$)")
        ax.set_yscale("log")
        ax.set_title(f"trajectory error along {lab_axis}")
        ax.legend(fontsize=7)
    fig.suptitle("Tracking: mean over test trials, +- std over noise draws (lower is better)")
    return fig


def _arrows(ax, p, color, every: int = 25):
    for k in range(every // 2, len(p) - 1, every):
        d = p[k + 1, :2] - p[k, :2]
        if np.hypot(*d) > 0:
            ax.annotate(
                "",
                xy=p[k, :2] + 2.0 * d,
                xytext=p[k, :2],
                arrowprops={"arrowstyle": "-|>", "color": color, "lw": 1.0},
            )


def figure_paths(results: dict, trial: int = 0):
    """The reference and every controller's path (test trial 0, noise draw 0) with start markers
    and direction arrows (top), and the distance to the reference over time (bottom), one
    column per noise level."""
    cfg = results["config"]
    ref: Reference = results["reference"]
    ests = results["estimators"]
    ncol = len(cfg.noise_levels)
    fig = new_figure((3.8 * ncol, 7.2))
    axes = fig.subplots(2, ncol, squeeze=False)
    for i, c in enumerate(cfg.noise_levels):
        d0 = next(d for d in results["draws"] if d["c"] == float(c) and d["draw"] == 0)
        ax, ax2 = axes[0, i], axes[1, i]
        ax.plot(ref.xy[:, 0], ref.xy[:, 1], "k--", lw=1.5, label="Reference")
        _arrows(ax, ref.poses, "k")
        paths = {n: results["base"][n][trial].poses for n in NOISE_FREE}
        paths["Noisy"] = d0["paths"]["Noisy"]
        for e in ests:
            paths[f"{PROPOSED} [{e}]"] = d0["paths"][e]
        for j, (name, p) in enumerate(paths.items()):
            col = _CTRL_COLORS.get(name, _EST_COLORS[(j - 4) % len(_EST_COLORS)])
            ax.plot(p[:, 0], p[:, 1], color=col, lw=1.1, label=name)
            _arrows(ax, p, col)
            ax2.plot(ref.t, 100 * np.linalg.norm(p[:, :2] - ref.xy, axis=1), color=col, lw=1.1)
        p0 = results["base"]["Nominal"][trial].poses[0]
        ax.plot(*ref.xy[0], "ks", ms=6, label="reference start")
        ax.plot(*p0[:2], "o", color="0.2", mfc="none", ms=8, label="robot start")
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"noise {100 * c:.0f}% (draw 0)")
        ax.set_xlabel("x (m)")
        ax.grid(alpha=0.3)
        ax2.set_xlabel("t (s)")
        ax2.grid(alpha=0.3)
    axes[0, 0].set_ylabel("y (m)")
    axes[1, 0].set_ylabel("distance to reference (cm)")
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{ref.name} tracking on the {cfg.plant} plant, test trial {trial}")
    return fig


def figure_input_error_series(results: dict, trial: int = 0):
    """Estimated and true input error along the Nominal run of one test trial (draw 0)."""
    cfg = results["config"]
    pts = results["points"]
    sel = pts["trial"] == trial
    t = results["reference"].t[: int(sel.sum())]
    fig = new_figure((11, 2.3 * len(cfg.noise_levels)))
    axes = fig.subplots(len(cfg.noise_levels), 2, squeeze=False)
    for i, c in enumerate(cfg.noise_levels):
        d0 = next(d for d in results["draws"] if d["c"] == float(c) and d["draw"] == 0)
        mean = np.mean([d["true"] for d in results["draws"] if d["c"] == float(c)], axis=0)
        for j, (name, unit) in enumerate((("v", "m/s"), ("$\\omega$", "rad/s"))):
            ax = axes[i, j]
            ax.plot(t, d0["true"][sel, j], color="k", lw=1.3, label="true u(K$_n$) - u(K)")
            ax.plot(t, mean[sel, j], color="0.6", lw=1.0, label="systematic (mean over draws)")
            for k, e in enumerate(results["estimators"]):
                ax.plot(
                    t,
                    d0["estimated"][e][sel, j],
                    lw=1.0,
                    ls="--",
                    color=_EST_COLORS[k % len(_EST_COLORS)],
                    label=f"estimated [{e}]",
                )
            ax.set_ylabel(f"{name} error ({unit})")
            ax.set_title(f"noise {100 * c:.0f}%", fontsize=9)
            if i == len(cfg.noise_levels) - 1:
                ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"Input error along the Nominal run, test trial {trial}, noise draw 0")
    return fig
