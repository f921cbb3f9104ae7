"""Robot study (paper Sec. VI-B): hierarchical Koopman tracking with noisy training data.

A simulated ROSbot 2.0 (:mod:`koopfast.systems.rosbot`) stands in for the paper's Gazebo robot.

* Model: EDMDc on ``z = [x, y, theta, v, omega]`` with the unicycle's physics in the dictionary,
  ``Psi = [1, x, y, theta, v, omega, sin th, cos th, v sin th, v cos th, omega sin th,
  omega cos th]`` (``Trigonometric(angles=[2], multipliers=[3, 4])``, Q = 12): the exact one-step
  map of the ideal unicycle is, to first order in the hold, linear in these features
  (``x+ = x + h v cos th``, ``y+ = y + h v sin th``, ``th+ = th + h omega``).
* Training: 10 open-loop trials of random chattering ``(v, omega)`` on the non-ideal plant; noise
  on x and y uniform on ``[0, c max|reference|]`` (``paper_uniform(c, [1, 2, 0])``).
* Controllers (:mod:`koopfast.robot`): Kanayama gives ``u_o``; the Koopman layer picks the input
  whose one-step prediction best meets the next reference pose, regularized towards ``u_o``.
  Nominal (K from clean data), Noisy (K from noisy data), Proposed (noisy K corrected by the
  second-order noise-mean estimate ``D = dK B``); plain Kanayama for context.
* Test: the semicircle ``[sin(2 pi t / T), 1 - cos(2 pi t / T)]``, ``t in [0, T/2]``, ``T = 20 s``,
  10 trials (initial offset and process-noise seed per trial, the same for every controller).
* Reported: the input error ``u(K_noisy) - u(K)`` (true) against its estimate
  ``u(K_noisy) - u(K_noisy - dK)`` at the states visited by the Proposed controller (paper
  Fig. 6), and the trajectory MSE in x and y of every controller (paper Fig. 7).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import warnings
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np

from .. import dictionary as kd
from ..edmd import EDMDc
from ..noise import add_noise, paper_uniform
from ..robot.control import KoopmanController, Trajectory, track
from ..robot.reference import semicircle
from ..robot.tracking import NominalController
from ..sensitivity import NoiseSensitivity
from ..systems.rosbot import Rosbot, RosbotParams, collect_rosbot

__all__ = ["RobotStudyConfig", "run_study", "write_outputs", "add_arguments", "main"]

CONTROLLERS = ("Kanayama", "Nominal", "Noisy", "Proposed")


@dataclass(frozen=True)
class RobotStudyConfig:
    """Every setting of the robot study (defaults: the full study).

    Attributes
    ----------
    noise_levels : tuple of float
        ``c`` of the training noise ``U[0, c max|reference|]`` on x and y.
    n_train_trials, n_train_steps : int
        Open-loop training trials and holds per trial.
    n_test_trials : int
        Closed-loop test trials per controller and noise level.
    period : float
        ``T`` of the semicircle reference [s]; the test lasts ``T / 2``.
    seed : int
        Root seed (training data, training noise, test trials are independent streams of it).
    v_range, omega_range, hold_steps : training command distribution (see ``collect_rosbot``).
    process_noise_std : float
        Plant process noise per 100 Hz substep, training and test.
    offset : (float, float)
        Test initial pose: x, y ~ U[-offset[0], offset[0]], theta ~ U[-offset[1], offset[1]].
    weights, rho, bounds, iters : the Koopman layer (see ``KoopmanController``).
    order : int
        Order of the noise-mean estimate of ``dK`` (2: with the covariance term).
    """

    noise_levels: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    n_train_trials: int = 10
    n_train_steps: int = 10000
    n_test_trials: int = 10
    period: float = 20.0
    seed: int = 0
    v_range: tuple[float, float] = (0.0, 0.8)
    omega_range: tuple[float, float] = (-3.0, 3.0)
    hold_steps: tuple[int, int] = (1, 5)
    process_noise_std: float = 0.001
    offset: tuple[float, float] = (0.1, 0.2)
    weights: tuple[float, ...] = (1.0, 1.0, 0.05)
    rho: tuple[float, float] = (0.002, 0.002)
    bounds: tuple[tuple[float, float], ...] = ((-1.0, 1.0), (-3.0, 3.0))
    iters: int = 20
    order: int = 2
    multipliers: tuple[int, ...] = (3, 4)

    @classmethod
    def quick(cls, **changes) -> RobotStudyConfig:
        """A small grid for smoke runs and tests."""
        base = cls(
            noise_levels=(0.5, 1.0),
            n_train_trials=4,
            n_train_steps=400,
            n_test_trials=2,
            period=10.0,
        )
        return replace(base, **changes)


def _dictionary(cfg: RobotStudyConfig) -> kd.Dictionary:
    return kd.Trigonometric(angles=[2], multipliers=list(cfg.multipliers))


class _NullProgress:
    def __init__(self, total: int = 0, desc: str = ""):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def update(self, n: int = 1) -> None:
        pass


def _seeds(seed: int) -> dict[str, np.random.SeedSequence]:
    train, noise, test = np.random.SeedSequence([int(seed), 2021]).spawn(3)
    return {"train": train, "noise": noise, "test": test}


def _test_cases(cfg: RobotStudyConfig) -> list[tuple[np.ndarray, np.random.SeedSequence]]:
    """(initial pose, process-noise seed) of every test trial."""
    ss_pose, ss_plant = _seeds(cfg.seed)["test"].spawn(2)
    rng = np.random.default_rng(ss_pose)
    cases = []
    for child in ss_plant.spawn(cfg.n_test_trials):
        p0 = np.array(
            [
                rng.uniform(-cfg.offset[0], cfg.offset[0]),
                rng.uniform(-cfg.offset[0], cfg.offset[0]),
                rng.uniform(-cfg.offset[1], cfg.offset[1]),
            ]
        )
        cases.append((p0, child))
    return cases


def _run_trials(ctrl, cfg: RobotStudyConfig, params: RosbotParams, ref, cases) -> list[Trajectory]:
    out = []
    for p0, ss in cases:
        plant = Rosbot(params, rng=np.random.default_rng(ss))
        out.append(track(plant, ctrl, ref, p0))
    return out


def _input_errors(
    trajs: list[Trajectory],
    clean: KoopmanController,
    noisy: KoopmanController,
    proposed: KoopmanController,
) -> list[dict[str, np.ndarray]]:
    """Per trajectory: true ``u(K_n) - u(K)`` and estimated ``u(K_n) - u(K_n - dK)``, (n-1, 2)."""
    out = []
    for tr in trajs:
        n = len(tr.commands)
        true, est = np.empty((n, 2)), np.empty((n, 2))
        for k in range(n):
            x, uo, tg = tr.poses[k], tr.nominal[k], tr.targets[k]
            un = noisy.refine(x, uo, tg)
            true[k] = un - clean.refine(x, uo, tg)
            est[k] = un - proposed.refine(x, uo, tg)
        out.append({"true": true, "estimated": est})
    return out


def run_study(cfg: RobotStudyConfig, progress=None) -> dict:
    """Runs the study; returns a dict of plain numbers and arrays (see :func:`write_outputs`).

    Parameters
    ----------
    cfg : RobotStudyConfig
    progress : callable (total, desc) -> context manager with ``update()``, optional
    """
    t_start = time.perf_counter()
    prog = progress or _NullProgress
    seeds = _seeds(cfg.seed)
    params = RosbotParams(process_noise_std=cfg.process_noise_std)
    X, U = collect_rosbot(
        cfg.n_train_trials,
        cfg.n_train_steps,
        rng=np.random.default_rng(seeds["train"]),
        params=params,
        v_range=cfg.v_range,
        omega_range=cfg.omega_range,
        hold_steps=cfg.hold_steps,
    )
    ref = semicircle(cfg.period, params.hold)
    scale = np.array([np.max(np.abs(ref.xy[:, 0])), np.max(np.abs(ref.xy[:, 1])), 0.0])
    kw = dict(weights=cfg.weights, rho=cfg.rho, bounds=cfg.bounds, iters=cfg.iters, horizon=1)
    clean = EDMDc(_dictionary(cfg)).fit(X, U)
    cases = _test_cases(cfg)
    n_work = cfg.n_test_trials * (2 + 2 * len(cfg.noise_levels))
    levels = []
    with prog(n_work, "robot trials") as bar:
        c_kan = NominalController()
        c_nom = KoopmanController(clean, name="Nominal", **kw)
        base = {}
        for name, ctrl in (("Kanayama", c_kan), ("Nominal", c_nom)):
            base[name] = _run_trials(ctrl, cfg, params, ref, cases)
            bar.update(cfg.n_test_trials)
        noise_rngs = [np.random.default_rng(s) for s in seeds["noise"].spawn(len(cfg.noise_levels))]
        for c, nrng in zip(cfg.noise_levels, noise_rngs, strict=True):
            noise = paper_uniform(c, scale)
            Xn = add_noise(X, noise, rng=nrng)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")  # rank warnings are reported via the numbers
                noisy = EDMDc(_dictionary(cfg)).fit(Xn, U)
                sens = NoiseSensitivity(noisy, noise, order=cfg.order, n_samples=0)
            c_noisy = KoopmanController(noisy, name="Noisy", **kw)
            c_prop = KoopmanController(noisy, sens, name="Proposed", **kw)
            trajs = dict(base)
            for name, ctrl in (("Noisy", c_noisy), ("Proposed", c_prop)):
                trajs[name] = _run_trials(ctrl, cfg, params, ref, cases)
                bar.update(cfg.n_test_trials)
            du = _input_errors(trajs["Proposed"], c_nom, c_noisy, c_prop)
            dk_true = noisy.koopman_operator_ - clean.koopman_operator_
            sel = noisy.selection_[:3]
            levels.append(
                {
                    "c": float(c),
                    "trajectories": trajs,
                    "input_errors": du,
                    "dF_true": dk_true[:, sel],
                    "dF_estimated": sens.delta_koopman_[:, sel],
                }
            )
    return {
        "config": cfg,
        "reference": ref,
        "noise_scale": scale,
        "n_pairs": int(clean.n_pairs_),
        "train_spread": [float(np.std(np.vstack(X)[:, i])) for i in range(2)],
        "levels": levels,
        "seconds": time.perf_counter() - t_start,
    }


# -- summaries ---------------------------------------------------------------------------------
def summarize(results: dict) -> dict:
    """Tables of the study: input-error rows (Fig. 6) and trajectory rows (Fig. 7)."""
    du_rows, traj_rows = [], []
    for lv in results["levels"]:
        c = lv["c"]
        errs = lv["input_errors"]
        mse_true = np.array([np.mean(e["true"] ** 2, axis=0) for e in errs])  # (trials, 2)
        mse_diff = np.array([np.mean((e["estimated"] - e["true"]) ** 2, axis=0) for e in errs])
        mse_raw = mse_true.mean(axis=0)
        mse_d = mse_diff.mean(axis=0)
        for j, name in enumerate(("v", "omega")):
            du_rows.append(
                {
                    "c": c,
                    "input": name,
                    "mse_true": float(mse_raw[j]),
                    "mse_est_minus_true": float(mse_d[j]),
                    "relative_mse": float(mse_d[j] / mse_raw[j]) if mse_raw[j] > 0 else math.nan,
                    "explained": float(1.0 - mse_d[j] / mse_raw[j]) if mse_raw[j] > 0 else math.nan,
                    "explained_trial_median": float(
                        np.median(1.0 - mse_diff[:, j] / mse_true[:, j])
                    ),
                }
            )
        for name in CONTROLLERS:
            m = np.array([t.mse() for t in lv["trajectories"][name]])  # (trials, 2)
            traj_rows.append(
                {
                    "c": c,
                    "controller": name,
                    "mse_x": float(m[:, 0].mean()),
                    "mse_y": float(m[:, 1].mean()),
                    "mse_xy": float(m.sum(axis=1).mean()),
                    "std_xy": float(m.sum(axis=1).std()),
                }
            )
    return {"input_error": du_rows, "trajectory": traj_rows}


def _checks(summary: dict) -> list[dict]:
    """The study's acceptance criteria, evaluated (never tuned on)."""
    out = []
    for r in summary["input_error"]:
        if r["input"] == "v" and r["c"] >= 0.5:
            out.append(
                {
                    "criterion": f"estimate explains >= 50% of MSE of true v error, c={r['c']:g}",
                    "value": r["explained"],
                    "pass": bool(r["explained"] >= 0.5),
                }
            )
    by = {(r["c"], r["controller"]): r for r in summary["trajectory"]}
    for c in sorted({r["c"] for r in summary["trajectory"]}):
        if c >= 0.75:
            p, n = by[(c, "Proposed")]["mse_xy"], by[(c, "Noisy")]["mse_xy"]
            out.append(
                {
                    "criterion": f"Proposed tracks at least as well as Noisy (MSE x+y), c={c:g}",
                    "value": p / n,
                    "pass": bool(p <= n),
                }
            )
    return out


# -- figures -----------------------------------------------------------------------------------
def _figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def figure_input_error(summary: dict):
    """Paper Fig. 6: MSE of the estimated vs true input error, v and omega, per noise level."""
    fig = _figure((10, 4))
    axes = fig.subplots(1, 2)
    rows = summary["input_error"]
    for ax, name, unit in zip(axes, ("v", "omega"), ("(m/s)$^2$", "(rad/s)$^2$"), strict=True):
        rs = [r for r in rows if r["input"] == name]
        cs = np.array([r["c"] for r in rs])
        x = np.arange(len(cs))
        ax.bar(
            x - 0.2,
            [r["mse_true"] for r in rs],
            0.4,
            label="MSE(true error)  (no correction)",
            color="0.65",
        )
        ax.bar(
            x + 0.2,
            [r["mse_est_minus_true"] for r in rs],
            0.4,
            label="MSE(estimated - true)",
            color="tab:blue",
        )
        for xi, r in zip(x, rs, strict=True):
            ax.annotate(
                f"{100 * r['explained']:.0f}%",
                (xi + 0.2, r["mse_est_minus_true"]),
                ha="center",
                va="bottom",
                fontsize=9,
                xytext=(0, 2),
                textcoords="offset points",
            )
        ax.set_xticks(x, [f"{100 * c:.0f}%" for c in cs])
        ax.set_xlabel("noise level c (of max |reference|)")
        ax.set_ylabel(f"MSE {unit}")
        ax.set_yscale("log")
        lo = min(min(r["mse_true"], r["mse_est_minus_true"]) for r in rs)
        hi = max(max(r["mse_true"], r["mse_est_minus_true"]) for r in rs)
        ax.set_ylim(lo / 2, hi * 12)  # headroom for the legend and the labels
        label = "linear velocity v" if name == "v" else "angular velocity $\\omega$"
        ax.set_title(f"{label}: input error u(K$_n$) - u(K)")
        ax.legend(fontsize=8, loc="upper left")
    fig.suptitle("Estimated vs true input error (numbers: share of the true MSE explained)")
    return fig


def figure_trajectory_mse(summary: dict):
    """Paper Fig. 7: trajectory MSE along x and y per controller and noise level."""
    fig = _figure((10, 4))
    axes = fig.subplots(1, 2)
    rows = summary["trajectory"]
    cs = sorted({r["c"] for r in rows})
    colors = {"Kanayama": "0.6", "Nominal": "tab:green", "Noisy": "tab:red", "Proposed": "tab:blue"}
    w = 0.8 / len(CONTROLLERS)
    for ax, key, lab in zip(axes, ("mse_x", "mse_y"), ("x", "y"), strict=True):
        x = np.arange(len(cs))
        for i, name in enumerate(CONTROLLERS):
            vals = [
                next(r[key] for r in rows if r["c"] == c and r["controller"] == name) for c in cs
            ]
            ax.bar(
                x + (i - (len(CONTROLLERS) - 1) / 2) * w, vals, w, label=name, color=colors[name]
            )
        ax.set_xticks(x, [f"{100 * c:.0f}%" for c in cs])
        ax.set_xlabel("noise level c (of max |reference|)")
        ax.set_ylabel(f"MSE of {lab} (m$^2$)")
        ax.set_yscale("log")
        ax.set_title(f"trajectory error along {lab}")
        ax.legend(fontsize=8)
    fig.suptitle("Tracking the semicircle: mean over test trials (lower is better)")
    return fig


def figure_paths(results: dict, trial: int = 0):
    """The reference and the controllers' paths (top) and their distance to the reference over
    time (bottom), one column per noise level (test trial ``trial``)."""
    lv = results["levels"]
    ncol = len(lv)
    fig = _figure((3.6 * ncol, 6.6))
    axes = fig.subplots(2, ncol, squeeze=False)
    ref = results["reference"]
    colors = {"Nominal": "tab:green", "Noisy": "tab:red", "Proposed": "tab:blue"}
    for i, level in enumerate(lv):
        ax, ax2 = axes[0, i], axes[1, i]
        ax.plot(ref.xy[:, 0], ref.xy[:, 1], "k--", lw=1.5, label="Reference")
        for name, col in colors.items():
            p = level["trajectories"][name][trial].poses
            ax.plot(p[:, 0], p[:, 1], color=col, lw=1.2, label=name)
            ax2.plot(ref.t, 100 * np.linalg.norm(p[:, :2] - ref.xy, axis=1), color=col, lw=1.2)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_title(f"noise {100 * level['c']:.0f}%")
        ax.set_xlabel("x (m)")
        ax.grid(alpha=0.3)
        ax2.set_xlabel("t (s)")
        ax2.grid(alpha=0.3)
    axes[0, 0].set_ylabel("y (m)")
    axes[1, 0].set_ylabel("distance to reference (cm)")
    axes[0, 0].legend(fontsize=8, loc="lower left")
    fig.suptitle(f"Semicircle tracking, test trial {trial}")
    return fig


def figure_input_error_series(results: dict, trial: int = 0):
    """Estimated and true input error along the Proposed run of one trial, per noise level."""
    lv = results["levels"]
    fig = _figure((10, 2.3 * len(lv)))
    axes = np.atleast_2d(fig.subplots(len(lv), 2, squeeze=False))
    t = results["reference"].t[:-1]
    for i, level in enumerate(lv):
        e = level["input_errors"][trial]
        for j, (name, unit) in enumerate((("v", "m/s"), ("$\\omega$", "rad/s"))):
            ax = axes[i, j]
            ax.plot(t, e["true"][:, j], color="k", lw=1.3, label="true u(K$_n$) - u(K)")
            ax.plot(t, e["estimated"][:, j], color="tab:blue", lw=1.1, ls="--", label="estimated")
            ax.set_ylabel(f"{name} error ({unit})")
            ax.set_title(f"noise {100 * level['c']:.0f}%", fontsize=9)
            if i == len(lv) - 1:
                ax.set_xlabel("t (s)")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle(f"Input error along the Proposed run, test trial {trial}")
    return fig


# -- outputs -----------------------------------------------------------------------------------
def _report_helpers():
    try:
        from .. import report as rp

        return rp
    except ImportError:  # pragma: no cover - report.py is part of the package
        return None


def _json_config(cfg: RobotStudyConfig) -> dict:
    d = asdict(cfg)
    d["dictionary"] = repr(_dictionary(cfg))
    return d


def write_outputs(
    results: dict, out: str | Path, figures: bool = True, command: str | None = None
) -> dict:
    """Writes ``results.json``, ``input_error.csv``, ``trajectory.csv``, ``report.md`` and the
    PNG figures into ``out``; returns the summary."""
    rp = _report_helpers()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(results)
    checks = _checks(summary)
    cfg = results["config"]
    levels_json = []
    for lv in results["levels"]:
        levels_json.append(
            {
                "c": lv["c"],
                "trajectory_mse": {
                    name: [t.mse().tolist() for t in lv["trajectories"][name]]
                    for name in CONTROLLERS
                },
                "input_error_mse_true": [
                    np.mean(e["true"] ** 2, axis=0).tolist() for e in lv["input_errors"]
                ],
                "input_error_mse_est_minus_true": [
                    np.mean((e["estimated"] - e["true"]) ** 2, axis=0).tolist()
                    for e in lv["input_errors"]
                ],
                "dF_relative_error": float(
                    np.linalg.norm(lv["dF_estimated"] - lv["dF_true"])
                    / np.linalg.norm(lv["dF_true"])
                ),
            }
        )
    payload = {
        "study": "robot",
        "config": _json_config(cfg),
        "n_pairs": results["n_pairs"],
        "train_spread_xy": results["train_spread"],
        "noise_scale": results["noise_scale"].tolist(),
        "summary": summary,
        "checks": checks,
        "levels": levels_json,
        "seconds": results["seconds"],
    }
    rp.atomic_write_json(out / "results.json", payload)
    rp.write_csv(out / "input_error.csv", summary["input_error"])
    rp.write_csv(out / "trajectory.csv", summary["trajectory"])
    figs = {}
    if figures:
        for fname, fn in (
            ("fig6_input_error.png", lambda: figure_input_error(summary)),
            ("fig7_trajectory_mse.png", lambda: figure_trajectory_mse(summary)),
            ("paths.png", lambda: figure_paths(results)),
            ("input_error_series.png", lambda: figure_input_error_series(results)),
        ):
            rp.save_figure(fn(), out / fname)
            figs[fname] = fname
    rp.atomic_write_text(out / "report.md", _markdown(results, summary, checks, figs, command))
    return summary


def _markdown(results, summary, checks, figs, command) -> str:
    rp = _report_helpers()
    cfg = results["config"]
    lines = ["## Robot study (paper Sec. VI-B)\n"]
    if command:
        lines.append(f"Command: `{command}`\n")
    lines.append(
        f"Simulated ROSbot 2.0 (speed limit 1 m/s, 1.5 m/s^2 ramp, yaw gain 1/1.106, distance gain "
        f"1/1.042, process noise {cfg.process_noise_std:g} per 100 Hz substep). Training: "
        f"{cfg.n_train_trials} open-loop trials x {cfg.n_train_steps} holds of chattering commands "
        f"v ~ U{list(cfg.v_range)}, omega ~ U{list(cfg.omega_range)}, held {cfg.hold_steps[0]}-"
        f"{cfg.hold_steps[1]} holds (M = {results['n_pairs']} pairs; spread of x, y: "
        f"{results['train_spread'][0]:.2f} m, {results['train_spread'][1]:.2f} m). Noise on x, y: "
        f"U[0, c max|ref|] with max|ref| = ({results['noise_scale'][0]:g}, "
        f"{results['noise_scale'][1]:g}) m. Dictionary `{_dictionary(cfg)!r}`. Test: "
        f"semicircle with T = {cfg.period:g} s for T/2, {cfg.n_test_trials} trials (initial offset "
        f"x, y ~ U[+-{cfg.offset[0]:g}] m, theta ~ U[+-{cfg.offset[1]:g}] rad, own process-noise "
        f"seed), root seed {cfg.seed}.\n"
    )
    lines.append(
        "Controller: Kanayama (designed on the ideal unicycle) gives u_o; the Koopman layer "
        "returns argmin_u sum_i w_i (pred_i(x_t, u) - r_i,t+1)^2 + sum_j rho_j (u_j - u_o,j)^2 "
        "within the "
        f"bounds {[list(b) for b in cfg.bounds]}, with pred = Psi([x_t, u]) F on (x, y, theta), "
        f"w = {list(cfg.weights)}, rho = {list(cfg.rho)}. F = K B (Nominal: clean K; "
        "Noisy: noisy K); "
        f"Proposed: F - D, D = dK B from the order-{cfg.order} noise-mean estimate. The true input "
        "error is u(K_noisy) - u(K_clean), the estimate u(K_noisy) - u(K_noisy - dK), both at the "
        "states, nominal inputs and targets of the Proposed runs.\n"
    )
    lines.append("### Input error (paper Fig. 6)\n")
    lines.append(
        "`explained` = 1 - MSE(estimated - true) / MSE(true), both MSEs averaged over the test "
        "trials (1 = perfect, 0 = no better than no correction).\n"
    )
    lines.append(
        rp.markdown_table(
            summary["input_error"],
            [
                "c",
                "input",
                ("mse_true", "MSE(true)"),
                ("mse_est_minus_true", "MSE(est - true)"),
                "explained",
                ("explained_trial_median", "explained (median over trials)"),
            ],
        )
    )
    lines.append("\n### Trajectory error (paper Fig. 7)\n")
    lines.append("Mean over test trials of the MSE against the reference [m^2].\n")
    lines.append(
        rp.markdown_table(
            summary["trajectory"],
            [
                "c",
                "controller",
                ("mse_x", "MSE x"),
                ("mse_y", "MSE y"),
                ("mse_xy", "MSE x + y"),
                ("std_xy", "std over trials (x + y)"),
            ],
        )
    )
    lines.append("\n### Checks\n")
    lines.append(rp.markdown_table(checks, ["criterion", "value", "pass"]))
    if figs:
        lines.append("\n### Figures\n")
        for f in figs:
            lines.append(f"![{f}]({f})\n")
    lines.append(f"\nRun time: {results['seconds']:.1f} s.\n")
    return "\n".join(lines)


# -- command line ------------------------------------------------------------------------------
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``koopfast study robot``."""
    parser.add_argument("--out", required=True, help="output folder (created if needed)")
    parser.add_argument(
        "--noise", help="noise levels c, comma-separated (default 0.25,0.5,0.75,1.0)"
    )
    parser.add_argument(
        "--trials", type=int, help="test trials per controller and level (default 10)"
    )
    parser.add_argument(
        "--train-steps",
        type=int,
        help="holds per open-loop training trial (default 10000; 10 trials). More data shrinks "
        "the random part of the model error, which noise statistics cannot predict",
    )
    parser.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    parser.add_argument("--quick", action="store_true", help="small grid (smoke run)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def _usage_error(msg: str) -> Exception:
    try:
        from . import StudyUsageError

        return StudyUsageError(msg)
    except ImportError:  # pragma: no cover
        return ValueError(msg)


def config_from_args(args: argparse.Namespace) -> RobotStudyConfig:
    """The configuration given by the command line; raises ``StudyUsageError`` on bad input."""
    cfg = RobotStudyConfig.quick() if getattr(args, "quick", False) else RobotStudyConfig()
    changes: dict = {"seed": int(args.seed)}
    if getattr(args, "noise", None):
        try:
            levels = tuple(float(s) for s in args.noise.split(",") if s.strip())
        except ValueError:
            raise _usage_error(
                f"--noise: not a comma-separated list of numbers: {args.noise!r}"
            ) from None
        if not levels or any(not (math.isfinite(c) and c >= 0) for c in levels):
            raise _usage_error(f"--noise: levels must be finite numbers >= 0, got {args.noise!r}")
        changes["noise_levels"] = levels
    if getattr(args, "trials", None) is not None:
        if args.trials < 1:
            raise _usage_error(f"--trials must be >= 1, got {args.trials}")
        changes["n_test_trials"] = int(args.trials)
    if getattr(args, "train_steps", None) is not None:
        if args.train_steps < 2:
            raise _usage_error(f"--train-steps must be >= 2, got {args.train_steps}")
        changes["n_train_steps"] = int(args.train_steps)
    if not getattr(args, "no_figures", False):
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise _usage_error(
                "the figures need matplotlib: pip install 'koopfast[report]' (or pass --no-figures)"
            ) from None
    return replace(cfg, **changes)


def main(args: argparse.Namespace) -> int:
    """Runs ``koopfast study robot``; returns the exit code (0)."""
    cfg = config_from_args(args)
    rp = _report_helpers()
    try:
        out = rp.ensure_writable_dir(args.out)
    except OSError as e:
        raise _usage_error(f"--out: {e}") from None
    progress = None
    if not getattr(args, "no_progress", False):

        def progress(total, desc):
            return rp.Progress(total, desc)

    results = run_study(cfg, progress)
    summary = write_outputs(
        results,
        out,
        figures=not getattr(args, "no_figures", False),
        command=getattr(args, "command_line", None),
    )
    print(rp.text_table(summary["trajectory"]), file=sys.stderr)
    print(rp.text_table(summary["input_error"]), file=sys.stderr)
    print(f"report: {out / 'report.md'}")
    return 0
