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
  second-order form). The layer holds the input for ``H = 3`` holds and aims at the reference
  ``H`` holds ahead, with position-only weights.
* Test: a reference path (the paper's semicircle ``[sin(2 pi t / T), 1 - cos(2 pi t / T)]`` for
  ``T / 2``, ``T = 20 s``, by default), 10 trials (initial offset and process-noise seed per
  trial, the same for every controller and draw).
* Reported: the input error ``u(K_noisy) - u(K_clean)`` (true) against its estimate
  ``u(K_noisy) - u(K_noisy - dK)`` at the states, nominal inputs and targets of the Nominal runs
  (the same points for every draw, so the true error splits exactly into its mean over the noise
  draws, the systematic part, and the rest, the random part; paper Fig. 6), and the trajectory
  MSE in x and y of every controller (paper Fig. 7), as mean and standard deviation over draws.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from .. import dictionary as kd
from ..edmd import EDMDc
from ..noise import add_noise, paper_uniform
from ..robot.control import KoopmanController, Trajectory, track
from ..robot.reference import BUILTIN, Reference
from ..robot.tracking import NominalController
from ..robot.training import TrainingProtocol
from ..sensitivity import NoiseSensitivity
from ..systems.rosbot import Rosbot, RosbotParams

__all__ = [
    "PLANTS",
    "RobotStudyConfig",
    "decompose",
    "run_study",
    "summarize",
    "write_outputs",
    "add_arguments",
    "main",
]

#: Controllers whose runs do not depend on the training noise.
NOISE_FREE = ("Kanayama", "Ideal", "Nominal")
PROPOSED = "Proposed"
INPUTS = ("v", "omega")


def plant_params(name: str, process_noise_std: float) -> RosbotParams:
    """The plant ``name`` (a key of :data:`PLANTS`) with the given process noise."""
    return replace(PLANTS[name], process_noise_std=process_noise_std)


#: The study's plants: the ROSbot of the paper's simulation, and a degraded one.
PLANTS: dict[str, RosbotParams] = {
    "rosbot": RosbotParams(),
    "degraded": RosbotParams(yaw_gain=0.7, distance_gain=0.8),
}


@dataclass(frozen=True)
class RobotStudyConfig:
    """Every setting of the robot study (defaults: the full study).

    Attributes
    ----------
    noise_levels : tuple of float
        ``c`` of the training noise ``U[0, c max|reference|]`` on x and y.
    n_draws : int
        Independent noise draws per level (the training trajectories stay the same).
    protocol : TrainingProtocol
        Open-loop training trials (started at the reference's start pose).
    n_test_trials : int
        Closed-loop test trials per controller (and per draw for the noisy ones).
    plant : str
        ``"rosbot"`` or ``"degraded"`` (:data:`PLANTS`).
    reference : str
        A built-in reference (``semicircle``, ``figure_eight``, ``line_with_turn``).
    period : float
        ``T`` of the semicircle (the test lasts ``T / 2``) or of the figure-eight [s].
    seed : int
        Root seed (training data, ideal model data, noise, test trials: independent streams).
    process_noise_std : float
        Plant process noise per 100 Hz substep, training and test.
    offset : (float, float)
        Test initial pose: the reference's start pose plus x, y ~ U[+-offset[0]],
        theta ~ U[+-offset[1]].
    weights, rho, bounds, horizon, iters : the Koopman layer (see ``KoopmanController``).
    estimators : tuple of str
        Estimators of the Proposed controller: ``"default"`` (NoiseSensitivity's default) and
        named ones; duplicates (the default *is* a named one) are run once.
    multipliers : tuple of int
        The inputs multiplying sin/cos theta in the dictionary.
    """

    noise_levels: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    n_draws: int = 10
    protocol: TrainingProtocol = field(default_factory=TrainingProtocol)
    n_test_trials: int = 10
    plant: str = "rosbot"
    reference: str = "semicircle"
    period: float = 20.0
    seed: int = 0
    process_noise_std: float = 0.001
    offset: tuple[float, float] = (0.1, 0.2)
    weights: tuple[float, ...] = (1.0, 1.0, 0.0)
    rho: tuple[float, float] = (0.002, 0.002)
    bounds: tuple[tuple[float, float], ...] = ((-1.0, 1.0), (-3.0, 3.0))
    horizon: int = 3
    iters: int = 20
    estimators: tuple[str, ...] = ("default", "second_order")
    multipliers: tuple[int, ...] = (3, 4)

    @classmethod
    def quick(cls, **changes) -> RobotStudyConfig:
        """A small grid for smoke runs and tests."""
        base = cls(
            noise_levels=(0.5, 1.0),
            n_draws=2,
            protocol=TrainingProtocol(n_trials=4, n_holds=200),
            n_test_trials=2,
            period=10.0,
        )
        return replace(base, **changes)

    def validate(self) -> None:
        """Raises ``StudyUsageError`` naming the first bad setting."""
        if self.plant not in PLANTS:
            raise _usage_error(f"plant must be one of {', '.join(PLANTS)}, got {self.plant!r}")
        if self.reference not in BUILTIN:
            raise _usage_error(
                f"reference must be one of {', '.join(BUILTIN)}, got {self.reference!r}"
            )
        if not self.noise_levels or any(
            not (math.isfinite(c) and c >= 0) for c in self.noise_levels
        ):
            raise _usage_error(f"noise levels must be finite and >= 0, got {self.noise_levels}")
        for what in ("n_draws", "n_test_trials", "horizon", "iters"):
            if getattr(self, what) < 1:
                raise _usage_error(f"{what} must be >= 1, got {getattr(self, what)}")
        if not self.estimators:
            raise _usage_error("estimators must name at least one estimator")


def _usage_error(msg: str) -> Exception:
    from . import StudyUsageError

    return StudyUsageError(msg)


def _dictionary(cfg: RobotStudyConfig) -> kd.Dictionary:
    return kd.Trigonometric(angles=[2], multipliers=list(cfg.multipliers))


def _reference(cfg: RobotStudyConfig, hold: float) -> Reference:
    build = BUILTIN[cfg.reference]
    if cfg.reference in ("semicircle", "figure_eight"):
        return build(cfg.period, dt=hold)
    return build(dt=hold)


def _sensitivity(model: EDMDc, noise, estimator: str) -> tuple[NoiseSensitivity, str]:
    """``NoiseSensitivity`` with ``estimator`` ("default" = the library's default), and the name
    of the estimator actually used."""
    kw = {} if estimator == "default" else {"estimator": estimator}
    # No band is needed here (the study scores the estimate itself).
    sens = NoiseSensitivity(model, noise, n_samples=0, n_blocks=1, **kw)
    return sens, str(sens.estimator_)


class _NullProgress:
    def __init__(self, total: int = 0, desc: str = ""):
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def update(self, n: int = 1) -> None:
        pass


# =================================================================================================
# trials
# =================================================================================================
def _seeds(seed: int) -> dict[str, np.random.SeedSequence]:
    train, noise, test, ideal = np.random.SeedSequence([int(seed), 2021]).spawn(4)
    return {"train": train, "noise": noise, "test": test, "ideal": ideal}


def _test_cases(cfg: RobotStudyConfig, start: np.ndarray) -> list[tuple[np.ndarray, object]]:
    """(initial pose, process-noise seed) of every test trial."""
    ss_pose, ss_plant = _seeds(cfg.seed)["test"].spawn(2)
    rng = np.random.default_rng(ss_pose)
    cases = []
    for child in ss_plant.spawn(cfg.n_test_trials):
        off = rng.uniform(
            [-cfg.offset[0], -cfg.offset[0], -cfg.offset[1]],
            [cfg.offset[0], cfg.offset[0], cfg.offset[1]],
        )
        cases.append((start + off, child))
    return cases


def _run_trials(ctrl, params: RosbotParams, ref: Reference, cases) -> list[Trajectory]:
    return [track(Rosbot(params, rng=np.random.default_rng(ss)), ctrl, ref, p0) for p0, ss in cases]


def _controller(model, cfg: RobotStudyConfig, correction=None, name=None) -> KoopmanController:
    return KoopmanController(
        model,
        correction,
        weights=cfg.weights,
        rho=cfg.rho,
        bounds=cfg.bounds,
        horizon=cfg.horizon,
        iters=cfg.iters,
        name=name,
    )


def _refine_all(ctrl: KoopmanController, points: dict) -> np.ndarray:
    """``u_hat`` (N, 2) of ``ctrl`` at every evaluation point."""
    return np.array(
        [
            ctrl.refine(x, uo, t)
            for x, uo, t in zip(points["x"], points["u_o"], points["target"], strict=True)
        ]
    )


def _fit(X, U, cfg: RobotStudyConfig) -> EDMDc:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # rank warnings show up in the numbers
        return EDMDc(_dictionary(cfg)).fit(X, U)


@dataclass(frozen=True)
class DrawTask:
    """One noise draw at one level: everything a worker needs (picklable)."""

    cfg: RobotStudyConfig
    c: float
    draw: int
    noise_seed: np.random.SeedSequence
    X: list
    U: list
    scale: np.ndarray
    points: dict
    u_clean: np.ndarray
    k_clean: np.ndarray


def run_draw(task: DrawTask) -> dict:
    """Fits the noisy model of one draw, runs the Noisy and Proposed controllers on every test
    trial and evaluates the input errors at the evaluation points."""
    cfg = task.cfg
    params = plant_params(cfg.plant, cfg.process_noise_std)
    ref = _reference(cfg, params.hold)
    cases = _test_cases(cfg, ref.start_pose)
    noise = paper_uniform(task.c, task.scale)
    Xn = add_noise(task.X, noise, rng=np.random.default_rng(task.noise_seed))
    noisy = _fit(Xn, task.U, cfg)
    sens: dict[str, NoiseSensitivity] = {}
    requested: dict[str, str] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for est in cfg.estimators:
            s, used = _sensitivity(noisy, noise, est)
            requested[est] = used
            sens.setdefault(used, s)
    c_noisy = _controller(noisy, cfg, name="Noisy")
    u_noisy = _refine_all(c_noisy, task.points)
    sel = noisy.selection_[: noisy.nx_]
    dk_true = noisy.koopman_operator_ - task.k_clean
    out = {
        "c": task.c,
        "draw": task.draw,
        "requested": requested,
        "trajectory_mse": {"Noisy": [t.mse() for t in _run_trials(c_noisy, params, ref, cases)]},
        "true": u_noisy - task.u_clean,
        "estimated": {},
        "dF_relative_error": {},
        "delta_koopman": {},
        "k_noisy": noisy.koopman_operator_,
        "paths": {},
    }
    out["paths"]["Noisy"] = _run_trials(c_noisy, params, ref, cases[:1])[0].poses
    for used, s in sens.items():
        ctrl = _controller(noisy, cfg, s, name=f"{PROPOSED} [{used}]")
        runs = _run_trials(ctrl, params, ref, cases)
        out["trajectory_mse"][used] = [t.mse() for t in runs]
        out["paths"][used] = runs[0].poses
        out["estimated"][used] = u_noisy - _refine_all(ctrl, task.points)
        out["delta_koopman"][used] = s.delta_koopman_
        out["dF_relative_error"][used] = float(
            np.linalg.norm(s.delta_koopman_[:, sel] - dk_true[:, sel])
            / np.linalg.norm(dk_true[:, sel])
        )
    return out


def _worker_init(threads: int) -> None:
    os.environ.setdefault("RAYON_NUM_THREADS", str(threads))


def _run_draws(tasks: list[DrawTask], workers: int, on_done) -> list[dict]:
    if workers <= 1 or len(tasks) <= 1:
        out = []
        for t in tasks:
            out.append(run_draw(t))
            on_done()
        return out
    import concurrent.futures as cf
    import multiprocessing as mp

    n = min(workers, len(tasks))
    results: list[dict | None] = [None] * len(tasks)
    pool = cf.ProcessPoolExecutor(
        n, mp_context=mp.get_context("spawn"), initializer=_worker_init, initargs=(1,)
    )
    try:
        futs = {pool.submit(run_draw, t): i for i, t in enumerate(tasks)}
        for f in cf.as_completed(futs):
            results[futs[f]] = f.result()
            on_done()
    except BaseException:
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown(wait=True)
    return results  # type: ignore[return-value]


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
    prog = progress or _NullProgress
    seeds = _seeds(cfg.seed)
    params = plant_params(cfg.plant, cfg.process_noise_std)
    ref = _reference(cfg, params.hold)
    start = ref.start_pose
    X, U = cfg.protocol.collect(params, start, rng=np.random.default_rng(seeds["train"]))
    Xi, Ui = cfg.protocol.collect(
        RosbotParams.ideal(params.hold, params.rate),
        start,
        rng=np.random.default_rng(seeds["ideal"]),
    )
    scale = np.array([np.max(np.abs(ref.xy[:, 0])), np.max(np.abs(ref.xy[:, 1])), 0.0])
    clean, ideal = _fit(X, U, cfg), _fit(Xi, Ui, cfg)
    cases = _test_cases(cfg, start)
    n_draw_tasks = len(cfg.noise_levels) * cfg.n_draws
    with prog(3 + n_draw_tasks, f"robot study ({cfg.plant})") as bar:
        c_nom = _controller(clean, cfg, name="Nominal")
        base: dict[str, list[Trajectory]] = {}
        for name, ctrl in (
            ("Kanayama", NominalController()),
            ("Ideal", _controller(ideal, cfg, name="Ideal")),
            ("Nominal", c_nom),
        ):
            base[name] = _run_trials(ctrl, params, ref, cases)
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
        u_clean = _refine_all(c_nom, points)
        noise_seeds = seeds["noise"].spawn(len(cfg.noise_levels))
        tasks = [
            DrawTask(cfg, float(c), d, ss, X, U, scale, points, u_clean, clean.koopman_operator_)
            for c, level_ss in zip(cfg.noise_levels, noise_seeds, strict=True)
            for d, ss in enumerate(level_ss.spawn(cfg.n_draws))
        ]
        draws = _run_draws(tasks, workers, bar.update)
    used = sorted({u for d in draws for u in d["estimated"]}, key=_estimator_order)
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
        "draws": draws,
        "estimators": used,
        "requested": draws[0]["requested"] if draws else {},
        "workers": int(workers),
        "seconds": time.perf_counter() - t_start,
    }


def _estimator_order(name: str) -> tuple[int, str]:
    order = ("deconvolved", "second_order", "first_order")
    return (order.index(name) if name in order else len(order), name)


# =================================================================================================
# summaries
# =================================================================================================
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


def _explained(est: np.ndarray, true: np.ndarray) -> np.ndarray:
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
                per = np.array([_explained(d["estimated"][est], d["true"])[j] for d in lv])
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
            m = np.array([t.mse() for t in results["base"][name]])  # (trials, 2)
            traj_rows.append(
                _traj_row(c, name, "", plant, m[None], draws_vary=False),
            )
        for name, key in [("Noisy", "Noisy")] + [(PROPOSED, e) for e in ests]:
            m = np.array([d["trajectory_mse"][key] for d in lv])  # (D, trials, 2)
            traj_rows.append(_traj_row(c, name, "" if name == "Noisy" else key, plant, m))
    return {"input_error": du_rows, "trajectory": traj_rows, "decomposition": dec_rows}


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


def _row(rows, **match):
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

    kan = _row(tr, c=c0, controller="Kanayama")["mse_xy"]
    nom = _row(tr, c=c0, controller="Nominal")["mse_xy"]
    ide = _row(tr, c=c0, controller="Ideal")["mse_xy"]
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
        p = _row(tr, c=c, controller=PROPOSED, estimator=default)
        n = _row(tr, c=c, controller="Noisy")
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


# =================================================================================================
# figures
# =================================================================================================
def _figure(size):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


_EST_COLORS = ("tab:blue", "tab:purple", "tab:cyan", "tab:olive")
_CTRL_COLORS = {
    "Kanayama": "0.55",
    "Ideal": "tab:orange",
    "Nominal": "tab:green",
    "Noisy": "tab:red",
}


def _label(row) -> str:
    return (
        f"{PROPOSED} [{row['estimator']}]" if row["controller"] == PROPOSED else row["controller"]
    )


def figure_input_error(summary: dict, estimators):
    """Paper Fig. 6: MSE of the true input error and of each estimate's miss (top), and the
    explained share against the ceiling set by the random part (bottom), per noise level, with
    the standard deviation over noise draws."""
    fig = _figure((11, 7))
    axes = fig.subplots(2, 2)
    rows, dec = summary["input_error"], summary["decomposition"]
    for col, (name, unit) in enumerate(zip(INPUTS, ("(m/s)$^2$", "(rad/s)$^2$"), strict=True)):
        ax, bx = axes[0, col], axes[1, col]
        cs = sorted({r["c"] for r in rows})
        x = np.arange(len(cs))
        w = 0.8 / (1 + len(estimators))
        first = [_row(rows, c=c, input=name, estimator=estimators[0]) for c in cs]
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
            rs = [_row(rows, c=c, input=name, estimator=est) for c in cs]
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
            ceil = [_row(dec, c=c, input=name)["ceiling"] for c in cs]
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
    fig = _figure((12, 4.2))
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
    fig = _figure((3.8 * ncol, 7.2))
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
    fig = _figure((11, 2.3 * len(cfg.noise_levels)))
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


# =================================================================================================
# outputs
# =================================================================================================
def _json_config(cfg: RobotStudyConfig) -> dict:
    d = asdict(cfg)
    d["dictionary"] = repr(_dictionary(cfg))
    return d


def write_outputs(
    results: dict, out: str | Path, figures: bool = True, command: str | None = None
) -> dict:
    """Writes ``results.json``, ``input_error.csv``, ``trajectory.csv``, ``decomposition.csv``,
    ``report.md`` and the PNG figures into ``out``; returns the summary."""
    from .. import report as rp

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    summary = summarize(results)
    chk = checks(results, summary)
    draws_json = [
        {
            "c": d["c"],
            "draw": d["draw"],
            "trajectory_mse": {k: np.asarray(v).tolist() for k, v in d["trajectory_mse"].items()},
            "input_error_mse_true": np.mean(d["true"] ** 2, axis=0).tolist(),
            "explained": {
                e: _explained(d["estimated"][e], d["true"]).tolist() for e in d["estimated"]
            },
            "dF_relative_error": d["dF_relative_error"],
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
    rp.atomic_write_json(out / "results.json", payload)
    rp.write_csv(out / "input_error.csv", summary["input_error"])
    rp.write_csv(out / "trajectory.csv", summary["trajectory"])
    rp.write_csv(out / "decomposition.csv", summary["decomposition"])
    figs = {}
    if figures:
        for fname, fn in (
            ("fig6_input_error.png", lambda: figure_input_error(summary, results["estimators"])),
            ("fig7_trajectory_mse.png", lambda: figure_trajectory_mse(summary)),
            ("paths.png", lambda: figure_paths(results)),
            ("input_error_series.png", lambda: figure_input_error_series(results)),
        ):
            rp.save_figure(fn(), out / fname)
            figs[fname] = fname
    rp.atomic_write_text(out / "report.md", _markdown(results, summary, chk, figs, command))
    return summary


def _plant_text(name: str, p: RosbotParams) -> str:
    return (
        f"`{name}`: speed limit {p.v_max:g} m/s, yaw-rate limit {p.omega_max:g} rad/s, "
        f"acceleration ramp {p.accel_limit:g} m/s^2, yaw-rate gain {p.yaw_gain:.4g}, distance "
        f"gain {p.distance_gain:.4g}, process noise {p.process_noise_std:g} per 100 Hz substep"
    )


def _markdown(results, summary, chk, figs, command) -> str:
    from .. import report as rp

    cfg: RobotStudyConfig = results["config"]
    pr = cfg.protocol
    ref: Reference = results["reference"]
    ests = results["estimators"]
    default = results["requested"].get("default", ests[0])
    lines = [f"## Robot study (paper Sec. VI-B), {cfg.plant} plant\n"]
    if command:
        lines.append(f"Command: `{command}`\n")
    lines.append(
        "Plants (simulated ROSbot 2.0, commands held 0.1 s, integrated at 100 Hz): "
        + "; ".join(_plant_text(n, plant_params(n, cfg.process_noise_std)) for n in PLANTS)
        + f". This run: **{cfg.plant}**. The tracking law is designed on the ideal unicycle.\n"
    )
    lines.append(
        f"Training: {pr.n_trials} open-loop trials x {pr.n_holds} holds from the test's start "
        f"pose, chattering commands v ~ U{list(pr.v_range)}, omega ~ U{list(pr.omega_range)}, "
        f"each held {pr.hold_steps[0]}-{pr.hold_steps[1]} holds (M = {results['n_pairs']} pairs; "
        f"spread of x, y: {results['train_spread'][0]:.2f} m, {results['train_spread'][1]:.2f} m). "
        f"Noise on x, y: U[0, c max|ref|] with max|ref| = ({results['noise_scale'][0]:g}, "
        f"{results['noise_scale'][1]:g}) m, {cfg.n_draws} independent draws per level. "
        f"Dictionary `{_dictionary(cfg)!r}`. Test: `{ref.name}` reference "
        f"({len(ref)} samples, {ref.duration:g} s), {cfg.n_test_trials} trials (initial offset "
        f"x, y ~ U[+-{cfg.offset[0]:g}] m, theta ~ U[+-{cfg.offset[1]:g}] rad, own process-noise "
        f"seed), root seed {cfg.seed}.\n"
    )
    lines.append(
        "Controllers: Kanayama (designed on the ideal unicycle) gives u_o; the Koopman layer "
        f"returns the input that, held for H = {cfg.horizon} holds, minimizes "
        "sum_i w_i (x^(H)_i - r_i,t+H)^2 + sum_j rho_j (u_j - u_o,j)^2 within the bounds "
        f"{[list(b) for b in cfg.bounds]}, with the rollout x^(k+1) = Psi([x^(k), u]) F, "
        f"w = {list(cfg.weights)} on (x, y, theta), rho = {list(cfg.rho)}. F = K B: Ideal (K "
        "fitted to the same protocol on the ideal unicycle: no robot data), Nominal (clean K), "
        "Noisy (noisy K); Proposed: F - D, D = dK B from `NoiseSensitivity` with the estimator "
        f"in brackets ({', '.join(ests)}; the library's default here: **{default}**). The true "
        "input error is u(K_noisy) - u(K_clean), the estimate u(K_noisy) - u(K_noisy - dK), both "
        "at the states, nominal inputs and targets of the Nominal runs (the same points for every "
        "draw).\n"
    )
    lines.append("### Input error (paper Fig. 6)\n")
    lines.append(
        "`explained` = 1 - MSE(estimated - true) / MSE(true) per noise draw (pooled over the test "
        "trials), mean and std over draws (1 = perfect, 0 = no better than no correction). "
        "`ceiling` = the systematic share of the true error (next table).\n"
    )
    lines.append(
        rp.markdown_table(
            summary["input_error"],
            [
                "c",
                "input",
                "estimator",
                ("mse_true", "MSE(true)"),
                ("mse_est_minus_true", "MSE(est - true)"),
                "explained",
                ("explained_std", "std"),
                "ceiling",
                ("dF_relative_error", "|dF est - dF true| / |dF true|"),
            ],
        )
    )
    lines.append("\n### Systematic and random parts of the true input error\n")
    lines.append(
        "Over the noise draws at one level the true error e_d splits into its mean (the "
        "systematic part, the errors-in-variables bias that noise statistics can predict) and "
        "the rest (the random part of one draw, which no estimate from noise statistics can "
        "predict). `systematic` = |E e|^2 and `random` = E|e - E e|^2 (unbiased over "
        f"{cfg.n_draws} draws), `ceiling` = systematic / MSE(true): the best explained share an "
        "estimate that does not depend on the particular draw can reach. The estimators here are "
        "computed from the noisy training data themselves, so they can see part of the draw's "
        "random part and exceed it (an explained share above the ceiling is that, not an "
        "error).\n"
    )
    lines.append(
        rp.markdown_table(
            summary["decomposition"],
            ["c", "input", ("mse_true", "MSE(true)"), "systematic", "random", "ceiling"],
        )
    )
    lines.append("\n### Trajectory error (paper Fig. 7)\n")
    lines.append(
        "MSE against the reference [m^2], mean over test trials; for Noisy and Proposed, mean "
        "and std over noise draws of that (Kanayama, Ideal and Nominal do not depend on the "
        "noise: their rows repeat). `std over trials` is the spread of single test trials.\n"
    )
    lines.append(
        rp.markdown_table(
            summary["trajectory"],
            [
                "c",
                "controller",
                "estimator",
                ("mse_x", "MSE x"),
                ("mse_y", "MSE y"),
                ("mse_xy", "MSE x + y"),
                ("std_xy", "std over draws"),
                ("median_xy", "median over draws"),
                ("std_trials_xy", "std over trials"),
            ],
        )
    )
    lines.append("\n### Checks (issue 10 targets; means over draws)\n")
    lines.append(rp.markdown_table(chk, ["criterion", "value", "pass", "detail"]))
    misses = [r for r in chk if not r["pass"]]
    if misses:
        lines.append("\nMissed targets, with the numbers that explain them:\n")
        for r in misses:
            lines.append(f"- {r['criterion']}: {r['value']:.3g} ({r['detail']})")
        lines.append(
            "\nAn explained share far below its ceiling is the estimator's miss (the systematic "
            "part is there to be predicted); a ceiling below the target means the random part of "
            "one noise draw dominates, which no draw-independent estimate can reach.\n"
        )
    if figs:
        lines.append("\n### Figures\n")
        for f in figs:
            lines.append(f"![{f}]({f})\n")
    lines.append(
        f"\nRun time: {results['seconds']:.1f} s ({results['workers']} worker process"
        f"{'es' if results['workers'] > 1 else ''}).\n"
    )
    return "\n".join(lines)


# =================================================================================================
# command line
# =================================================================================================
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``koopfast study robot``."""
    parser.add_argument("--out", required=True, help="output folder (created if needed)")
    parser.add_argument(
        "--plant",
        choices=sorted(PLANTS),
        default="rosbot",
        help="rosbot (default) or degraded (yaw-rate gain 0.7, distance gain 0.8)",
    )
    parser.add_argument(
        "--reference", choices=sorted(BUILTIN), default="semicircle", help="test path"
    )
    parser.add_argument(
        "--noise", help="noise levels c, comma-separated (default 0.25,0.5,0.75,1.0)"
    )
    parser.add_argument("--draws", type=int, help="noise draws per level (default 10)")
    parser.add_argument("--trials", type=int, help="test trials (default 10)")
    parser.add_argument("--train-trials", type=int, help="open-loop training trials (default 10)")
    parser.add_argument(
        "--train-steps",
        type=int,
        help="holds per open-loop training trial (default 300). Longer trials spread the "
        "training positions, which shrinks the noise-induced bias against the random part",
    )
    parser.add_argument("--horizon", type=int, help="holds H of the Koopman layer (default 3)")
    parser.add_argument("--seed", type=int, default=0, help="root seed (default 0)")
    parser.add_argument(
        "--workers", type=int, default=1, help="local worker processes for the noise draws"
    )
    parser.add_argument("--quick", action="store_true", help="small grid (smoke run)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> RobotStudyConfig:
    """The configuration given by the command line; raises ``StudyUsageError`` on bad input."""
    cfg = RobotStudyConfig.quick() if getattr(args, "quick", False) else RobotStudyConfig()
    changes: dict = {"seed": int(args.seed)}
    for opt in ("plant", "reference"):
        if getattr(args, opt, None) is not None:
            changes[opt] = getattr(args, opt)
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
    for opt, key, least in (
        ("draws", "n_draws", 2),
        ("trials", "n_test_trials", 1),
        ("horizon", "horizon", 1),
    ):
        val = getattr(args, opt, None)
        if val is not None:
            if val < least:
                raise _usage_error(f"--{opt} must be >= {least}, got {val}")
            changes[key] = int(val)
    proto = {}
    for opt, key, least in (("train_trials", "n_trials", 1), ("train_steps", "n_holds", 2)):
        val = getattr(args, opt, None)
        if val is not None:
            if val < least:
                raise _usage_error(f"--{opt.replace('_', '-')} must be >= {least}, got {val}")
            proto[key] = int(val)
    if proto:
        changes["protocol"] = replace(cfg.protocol, **proto)
    if getattr(args, "workers", 1) < 1:
        raise _usage_error(f"--workers must be >= 1, got {args.workers}")
    if not getattr(args, "no_figures", False):
        try:
            import matplotlib  # noqa: F401
        except ImportError:
            raise _usage_error(
                "the figures need matplotlib: pip install 'koopfast[report]' (or pass --no-figures)"
            ) from None
    cfg = replace(cfg, **changes)
    cfg.validate()
    return cfg


def main(args: argparse.Namespace) -> int:
    """Runs ``koopfast study robot``; returns the exit code (0)."""
    from .. import report as rp

    cfg = config_from_args(args)
    try:
        out = rp.ensure_writable_dir(args.out)
    except OSError as e:
        raise _usage_error(f"--out: {e}") from None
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
    print(f"report: {out / 'report.md'}")
    return 0
