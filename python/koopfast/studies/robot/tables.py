"""The robot study's tables: the input-error rows (paper Fig. 6), the trajectory rows (Fig. 7),
the split of the true input error into systematic and random parts, and issue 10's checks."""

from __future__ import annotations

import math

import numpy as np

from .config import RobotStudyConfig
from .trials import DECISIONS, ESTIMATED, INPUTS, NOISE_FREE, PLAIN, PROPOSED

__all__ = [
    "calibration",
    "checks",
    "decompose",
    "explained",
    "find_row",
    "relative",
    "summarize",
]

#: Issue 15's guarantee: no draw worse than this multiple of Kanayama's trajectory MSE.
WORST_VS_KANAYAMA = 1.25


def decompose(true: np.ndarray) -> dict:
    """Splits input errors over noise draws into their systematic and random parts.

    Parameters
    ----------
    true : ndarray, shape (D, N, k)
        The true error at ``N`` evaluation points for ``D >= 2`` independent noise draws.

    Returns
    -------
    dict of ndarrays (k,): ``total`` = mean squared error ``E|e|^2``; ``systematic`` = the mean
    square of its mean over draws, ``|E e|^2`` (unbiased: the sample mean's own variance,
    ``random / D``, is subtracted); ``random`` = ``E|e - E e|^2`` (unbiased sample variance);
    ``ceiling`` = ``systematic / total``, the share of the true error's MSE that an estimate
    not depending on the particular draw (a function of the noise statistics) can explain at
    best, since it cannot predict the random part. Averages run over the points too.
    """
    e = np.asarray(true, dtype=float)
    if e.ndim != 3 or e.shape[0] < 2:
        raise ValueError(f"true must have shape (D >= 2, N, k), got {e.shape}")
    d = e.shape[0]
    mean = e.mean(axis=0)  # (N, k)
    random = ((e - mean) ** 2).sum(axis=0).mean(axis=0) / (d - 1)
    systematic = (mean**2).mean(axis=0) - random / d
    total = (e**2).mean(axis=(0, 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        ceiling = np.where(total > 0, systematic / total, np.nan)
    return {"total": total, "systematic": systematic, "random": random, "ceiling": ceiling}


def explained(est: np.ndarray, true: np.ndarray) -> np.ndarray:
    """``1 - MSE(est - true) / MSE(true)`` per input (k,), pooled over the points."""
    return 1.0 - np.mean((est - true) ** 2, axis=0) / np.mean(true**2, axis=0)


def _mean_std(v) -> tuple[float, float]:
    a = np.asarray(v, dtype=float)
    return float(a.mean()), float(a.std(ddof=1)) if a.size > 1 else 0.0


def summarize(results: dict) -> dict:
    """Tables of the study: input-error rows (Fig. 6), trajectory rows (Fig. 7) and the
    decomposition of the true input error."""
    cfg: RobotStudyConfig = results["config"]
    plant = cfg.plant
    draws = results["draws"]
    ests = results["estimators"]
    du_rows, traj_rows, dec_rows = [], [], []
    for c in cfg.noise_levels:
        lv = [d for d in draws if d["c"] == float(c)]
        true = np.stack([d["true"] for d in lv])  # (D, N, 2)
        dec = decompose(true) if len(lv) > 1 else None
        for j, name in enumerate(INPUTS):
            if dec is not None:
                dec_rows.append(
                    {
                        "c": float(c),
                        "input": name,
                        "plant": plant,
                        "mse_true": float(dec["total"][j]),
                        "systematic": float(dec["systematic"][j]),
                        "random": float(dec["random"][j]),
                        "ceiling": float(dec["ceiling"][j]),
                    }
                )
            for est in ests:
                per = np.array([explained(d["estimated"][est], d["true"])[j] for d in lv])
                mse_t = np.array([np.mean(d["true"][:, j] ** 2) for d in lv])
                mse_d = np.array(
                    [np.mean((d["estimated"][est][:, j] - d["true"][:, j]) ** 2) for d in lv]
                )
                m, s = _mean_std(per)
                du_rows.append(
                    {
                        "c": float(c),
                        "input": name,
                        "estimator": est,
                        "plant": plant,
                        "explained": m,
                        "explained_std": s,
                        "mse_true": float(mse_t.mean()),
                        "mse_true_std": _mean_std(mse_t)[1],
                        "mse_est_minus_true": float(mse_d.mean()),
                        "mse_est_minus_true_std": _mean_std(mse_d)[1],
                        "ceiling": float(dec["ceiling"][j]) if dec is not None else math.nan,
                        "dF_relative_error": _mean_std([d["dF_relative_error"][est] for d in lv])[
                            0
                        ],
                    }
                )
        # Trajectories: the noise-free controllers once per level (their rows repeat), the
        # noisy ones as mean and std over draws of the mean over test trials.
        for name in NOISE_FREE:
            runs = np.array([t.mse() for t in results["base"][name]])  # (trials, 2)
            traj_rows.append(
                _traj_row(c, name, "", plant, runs[None], draws_vary=False),
            )
        for name, key in [("Noisy", "Noisy")] + [(PROPOSED, e) for e in ests]:
            runs = np.array([d["trajectory_mse"][key] for d in lv])  # (D, trials, 2)
            traj_rows.append(_traj_row(c, name, "" if name == "Noisy" else key, plant, runs))
        for e in ests:
            runs = np.array([d["plain"][e] for d in lv])
            traj_rows.append(_traj_row(c, PLAIN, e, plant, runs))
    return {
        "input_error": du_rows,
        "trajectory": traj_rows,
        "decomposition": dec_rows,
        "relative": relative(results),
        "calibration": calibration(results),
    }


def relative(results: dict) -> list[dict]:
    """Per noise level and noisy controller: the per-draw trajectory MSE (x + y, mean over test
    trials) over Kanayama's, as mean, worst and best over draws and the draws within
    :data:`WORST_VS_KANAYAMA`; the share of steps of each decision (:data:`DECISIONS`), the share
    of the refinement that shrunk steps kept, and the Newton iterations of the refinements."""
    cfg: RobotStudyConfig = results["config"]
    kan = float(np.mean([t.mse().sum() for t in results["base"]["Kanayama"]]))
    rows = []
    for c in cfg.noise_levels:
        lv = [d for d in results["draws"] if d["c"] == float(c)]
        # (controller, estimator, where its per-trial MSEs are, its key in "decisions")
        ctrls: list[tuple[str, str, tuple[str, str], str]] = [
            ("Noisy", "", ("trajectory_mse", "Noisy"), "Noisy")
        ]
        for e in results["estimators"]:
            ctrls.append((PROPOSED, e, ("trajectory_mse", e), e))
            ctrls.append((PLAIN, e, ("plain", e), f"{PLAIN} [{e}]"))
        for name, est, (part, key), dkey in ctrls:
            ratio = np.array([np.mean(np.sum(d[part][key], axis=1)) / kan for d in lv])
            row = {
                "c": float(c),
                "controller": name,
                "estimator": est,
                "plant": cfg.plant,
                "mean_vs_kanayama": float(ratio.mean()),
                "worst_vs_kanayama": float(ratio.max()),
                "best_vs_kanayama": float(ratio.min()),
                "draws_within": f"{int(np.sum(ratio <= WORST_VS_KANAYAMA))}/{ratio.size}",
            }
            dec = [d["decisions"][dkey] for d in lv]
            steps = sum(x["steps"] for x in dec)
            for k in DECISIONS:
                row[k] = sum(x["counts"][k] for x in dec) / steps
            kept = [x["kept_when_shrunk"] for x in dec if math.isfinite(x["kept_when_shrunk"])]
            row["kept_when_shrunk"] = float(np.mean(kept)) if kept else math.nan
            row["iterations_mean"] = float(np.mean([x["iterations_mean"] for x in dec]))
            row["iterations_max"] = int(max(x["iterations_max"] for x in dec))
            row["converged"] = float(np.mean([x["converged"] for x in dec]))
            rows.append(row)
    return rows


def calibration(results: dict) -> list[dict]:
    """The trust layer's band against the true error of its refinement, per noise level and
    estimator, at the evaluation points.

    At each point the layer gives ``u*`` (the corrected model's refinement) and its band
    standard deviation ``s`` (per input); the truth is ``u*_clean``, the refinement of the model
    fitted on the noise-free training data. Per input: ``z = (u* - u*_clean) / s`` over the
    points where ``s > 0`` for both inputs, pooled over the draws: ``rms_z`` (about 1 for a
    calibrated band; below 1 the band overstates the error, above 1 it understates it), its
    range over the draws, the share of ``|z| > 2`` (4.6 % for Gaussian errors), and
    ``refinement_in_std``, the median of ``|u*_clean - u_o| / s``: the true refinement in units
    of its band. A rule that applies a refinement only as far as it exceeds its error keeps
    little where that is about 1 or below, however well the band is calibrated.
    """
    cfg: RobotStudyConfig = results["config"]
    u_clean, u_o = results["u_clean"], results["points"]["u_o"]
    rows = []
    for c in cfg.noise_levels:
        lv = [d for d in results["draws"] if d["c"] == float(c)]
        for e in results["estimators"]:
            zs, sizes, shares = [], [], []
            for d in lv:
                s = d["band_std"][e]
                ok = np.all(s > 0, axis=1)
                shares.append(float(ok.mean()))
                zs.append((d["refined"][e][ok] - u_clean[ok]) / s[ok])
                sizes.append(np.abs(u_clean[ok] - u_o[ok]) / s[ok])
            z, size = np.concatenate(zs), np.concatenate(sizes)
            row = {"c": float(c), "estimator": e, "plant": cfg.plant}
            for j, name in enumerate(INPUTS):
                # A draw whose whole model fell back has no band anywhere: left out.
                per = [float(np.sqrt(np.mean(x[:, j] ** 2))) for x in zs if len(x)]
                empty = not per
                row[f"rms_z_{name}"] = math.nan if empty else float(np.sqrt(np.mean(z[:, j] ** 2)))
                row[f"rms_z_{name}_min"] = math.nan if empty else min(per)
                row[f"rms_z_{name}_max"] = math.nan if empty else max(per)
                row[f"beyond_2_{name}"] = math.nan if empty else float(np.mean(np.abs(z[:, j]) > 2))
                row[f"refinement_in_std_{name}"] = (
                    math.nan if empty else float(np.median(size[:, j]))
                )
            row["with_band"] = float(np.mean(shares))
            rows.append(row)
    return rows


def _traj_row(c, name, est, plant, m: np.ndarray, draws_vary: bool = True) -> dict:
    """``m`` (D, trials, 2): per-draw means over trials, then mean and std over draws."""
    per_draw = m.mean(axis=1)  # (D, 2)
    xy = per_draw.sum(axis=1)
    return {
        "c": float(c),
        "controller": name,
        "estimator": est,
        "plant": plant,
        "mse_x": float(per_draw[:, 0].mean()),
        "mse_y": float(per_draw[:, 1].mean()),
        "mse_xy": float(xy.mean()),
        "std_xy": _mean_std(xy)[1] if draws_vary else 0.0,
        "median_xy": float(np.median(xy)),
        "std_x": _mean_std(per_draw[:, 0])[1] if draws_vary else 0.0,
        "std_y": _mean_std(per_draw[:, 1])[1] if draws_vary else 0.0,
        "std_trials_xy": float(m.sum(axis=2).std(axis=1, ddof=1).mean()) if m.shape[1] > 1 else 0.0,
    }


def _estimated_checks(results: dict, tr, default: str, add) -> None:
    """Issue 14's targets: the noise std estimated from the training data (x, y within 10 % at
    every c, the noise-free heading below 10 % of x's) and Proposed with that noise within 1.3 x
    of Proposed with the known noise (trajectory MSE)."""
    cfg: RobotStudyConfig = results["config"]
    for c in cfg.noise_levels:
        lv = [d for d in results["draws"] if d["c"] == float(c)]
        est = np.array([d["noise_std_estimated"] for d in lv])  # (D, 3)
        true = np.array(lv[0]["noise_std_true"])
        rel = est[:, :2] / true[:2] - 1
        worst = float(np.max(np.abs(rel)))
        add(
            f"estimated x, y noise std within 10 %, c={c:g}",
            worst,
            worst <= 0.1,
            f"relative error over draws: x {rel[:, 0].mean():+.3f} (min {rel[:, 0].min():+.3f}, "
            f"max {rel[:, 0].max():+.3f}), y {rel[:, 1].mean():+.3f} (min {rel[:, 1].min():+.3f},"
            f" max {rel[:, 1].max():+.3f})",
        )
        head = float(np.max(est[:, 2] / est[:, 0]))
        add(
            f"estimated heading noise std < 10 % of x's, c={c:g}",
            head,
            head < 0.1,
            f"max over draws; heading std {est[:, 2].mean():.3g} (true 0)",
        )
        p = find_row(tr, c=c, controller=PROPOSED, estimator=ESTIMATED)
        k = find_row(tr, c=c, controller=PROPOSED, estimator=default)
        add(
            f"Proposed [{ESTIMATED}] <= 1.3 x Proposed [{default}], c={c:g}",
            p["mse_xy"] / k["mse_xy"],
            p["mse_xy"] <= 1.3 * k["mse_xy"],
            f"estimated {p['mse_xy']:.3g} +- {p['std_xy']:.2g}, known {k['mse_xy']:.3g} +- "
            f"{k['std_xy']:.2g}",
        )


def find_row(rows, **match):
    return next(r for r in rows if all(r[k] == v for k, v in match.items()))


def checks(results: dict, summary: dict) -> list[dict]:
    """The study's targets (issue 10), evaluated on the means over draws (never tuned on)."""
    cfg: RobotStudyConfig = results["config"]
    tr, du = summary["trajectory"], summary["input_error"]
    default = results["requested"].get("default", results["estimators"][0])
    c0 = cfg.noise_levels[0]
    out = []

    def add(criterion, value, ok, detail=""):
        out.append({"criterion": criterion, "value": value, "pass": bool(ok), "detail": detail})

    kan = find_row(tr, c=c0, controller="Kanayama")["mse_xy"]
    nom = find_row(tr, c=c0, controller="Nominal")["mse_xy"]
    ide = find_row(tr, c=c0, controller="Ideal")["mse_xy"]
    add(
        "Nominal <= 0.6 x Kanayama (trajectory MSE)",
        nom / kan,
        nom <= 0.6 * kan,
        f"Nominal {nom:.3g}, Kanayama {kan:.3g}",
    )
    if cfg.plant == "degraded":
        add(
            "degraded plant: Nominal < Ideal (no-data layer)",
            nom / ide,
            nom < ide,
            f"Nominal {nom:.3g}, Ideal {ide:.3g}",
        )
    for c in cfg.noise_levels:
        p = find_row(tr, c=c, controller=PROPOSED, estimator=default)
        n = find_row(tr, c=c, controller="Noisy")
        add(
            f"Proposed [{default}] <= 0.5 x Noisy, c={c:g}",
            p["mse_xy"] / n["mse_xy"],
            p["mse_xy"] <= 0.5 * n["mse_xy"],
            f"Proposed {p['mse_xy']:.3g} +- {p['std_xy']:.2g}, Noisy {n['mse_xy']:.3g} +- "
            f"{n['std_xy']:.2g}",
        )
        if c == c0:
            add(
                f"Proposed [{default}] <= 1.5 x Nominal, c={c:g}",
                p["mse_xy"] / nom,
                p["mse_xy"] <= 1.5 * nom,
                f"Proposed {p['mse_xy']:.3g}, Nominal {nom:.3g}",
            )
    # Issue 15: the trust layer does no harm in any draw, and keeps the benefit at low noise.
    rel = summary["relative"]
    mean_targets = {0.25: 0.6 if cfg.plant == "degraded" else 0.7}
    if cfg.plant != "degraded":
        mean_targets[0.5] = 1.0
    for c in cfg.noise_levels:
        r = find_row(rel, c=c, controller=PROPOSED, estimator=default)
        add(
            f"Proposed [{default}] <= {WORST_VS_KANAYAMA} x Kanayama in every draw, c={c:g}",
            r["worst_vs_kanayama"],
            r["worst_vs_kanayama"] <= WORST_VS_KANAYAMA,
            f"worst draw {r['worst_vs_kanayama']:.3g}, mean {r['mean_vs_kanayama']:.3g}, "
            f"{r['draws_within']} draws within",
        )
        if c in mean_targets:
            need = mean_targets[c]
            add(
                f"Proposed [{default}] mean over draws <= {need} x Kanayama, c={c:g}",
                r["mean_vs_kanayama"],
                r["mean_vs_kanayama"] <= need,
                f"mean {r['mean_vs_kanayama']:.3g}, best {r['best_vs_kanayama']:.3g}, worst "
                f"{r['worst_vs_kanayama']:.3g}",
            )
    if ESTIMATED in results["estimators"]:
        _estimated_checks(results, tr, default, add)
    for r in du:
        if r["estimator"] != default:
            continue
        if r["input"] == "v":
            need = 0.7
        elif r["c"] <= 0.75:
            need = 0.5
        else:
            continue
        add(
            f"explained share of the {r['input']} error >= {need}, c={r['c']:g}",
            r["explained"],
            r["explained"] >= need,
            f"{r['explained']:.2f} +- {r['explained_std']:.2f} over draws; ceiling (systematic "
            f"share) {r['ceiling']:.2f}",
        )
    return out
