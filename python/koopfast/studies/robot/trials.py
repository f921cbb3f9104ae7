"""The robot study's trials: the seeds, the test cases, the controllers, and one noise draw
(noisy fit, Noisy and Proposed runs, input errors at the evaluation points)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from ...edmd import EDMDc
from ...noise import add_noise, paper_uniform
from ...robot.control import KoopmanController, Trajectory, track
from ...robot.reference import Reference
from ...sensitivity import NoiseSensitivity
from ...systems.rosbot import Rosbot, RosbotParams
from .config import RobotStudyConfig, dictionary, plant_params, reference

__all__ = [
    "DECISIONS",
    "INPUTS",
    "NOISE_FREE",
    "PLAIN",
    "PROPOSED",
    "ESTIMATED",
    "DrawTask",
    "controller",
    "decisions",
    "estimator_order",
    "fit",
    "refine_all",
    "run_draw",
    "run_trials",
    "band_at",
    "seeds",
    "test_cases",
]

#: The Proposed controller's estimator with the noise estimated from the noisy training data
#: (``NoiseSensitivity(noisy, "estimate")``: deconvolved, zero mean assumed; issue 14).
ESTIMATED = "estimated_noise"
#: Controllers whose runs do not depend on the training noise.
NOISE_FREE = ("Kanayama", "Ideal", "Nominal")
PROPOSED = "Proposed"
#: The paper's plain correction (no trust layer), beside Proposed.
PLAIN = "Proposed (plain)"
#: What a trust-layer step can report, as ``status`` or ``status: reason``.
DECISIONS = (
    "trusted",
    "shrunk",
    "fallback: band",
    "fallback: support",
    "fallback: model",
    "fallback: numerical",
)
INPUTS = ("v", "omega")


def sensitivity(
    model: EDMDc, noise, estimator: str, random_state=None
) -> tuple[NoiseSensitivity, str]:
    """``NoiseSensitivity`` with ``estimator`` ("default" = the library's default) and the
    library's default band (the trust layer uses it), and the name of the estimator used.
    ``random_state`` seeds the expansions' ensemble band (the study passes one per draw, so that
    its results depend on the root seed alone)."""
    if estimator == ESTIMATED:
        # The noise estimated from the training data; its own standard error is the tolerance.
        sens = NoiseSensitivity(model, "estimate", random_state=random_state)
        return sens, ESTIMATED
    if estimator == "default":
        sens = NoiseSensitivity(model, noise, random_state=random_state)
    else:
        sens = NoiseSensitivity(model, noise, estimator=estimator, random_state=random_state)
    return sens, str(sens.estimator_)


# =================================================================================================
# trials
# =================================================================================================
def seeds(seed: int) -> dict[str, np.random.SeedSequence]:
    # A fifth child for the ensemble bands: the first four streams are those of spawn(4).
    train, noise, test, ideal, band = np.random.SeedSequence([int(seed), 2021]).spawn(5)
    return {"train": train, "noise": noise, "test": test, "ideal": ideal, "band": band}


def test_cases(
    cfg: RobotStudyConfig, start: np.ndarray
) -> list[tuple[np.ndarray, np.random.SeedSequence]]:
    """(initial pose, process-noise seed) of every test trial."""
    ss_pose, ss_plant = seeds(cfg.seed)["test"].spawn(2)
    rng = np.random.default_rng(ss_pose)
    cases = []
    for child in ss_plant.spawn(cfg.n_test_trials):
        off = rng.uniform(
            [-cfg.offset[0], -cfg.offset[0], -cfg.offset[1]],
            [cfg.offset[0], cfg.offset[0], cfg.offset[1]],
        )
        cases.append((start + off, child))
    return cases


def run_trials(ctrl, params: RosbotParams, ref: Reference, cases) -> list[Trajectory]:
    return [track(Rosbot(params, rng=np.random.default_rng(ss)), ctrl, ref, p0) for p0, ss in cases]


def controller(
    model, cfg: RobotStudyConfig, correction=None, name=None, trust: str | None = "band"
) -> KoopmanController:
    return KoopmanController(
        model,
        correction,
        weights=cfg.weights,
        rho=cfg.rho,
        bounds=cfg.bounds,
        horizon=cfg.horizon,
        iters=cfg.iters,
        trust=trust,
        trust_level=cfg.trust_level,
        name=name,
    )


def decisions(runs: list[Trajectory]) -> dict:
    """Steps of the runs per decision (:data:`DECISIONS`), the share of the refinement the
    shrunk steps kept (mean over those steps and inputs of ``|u - u_o| / |u* - u_o|``), and the
    refinements' Newton iterations (mean, max) and convergence share."""
    counts = dict.fromkeys(DECISIONS, 0)
    kept = []
    for t in runs:
        assert t.status is not None and t.reason is not None and t.refined is not None
        for k, (s, r) in enumerate(zip(t.status, t.reason, strict=True)):
            counts[f"{s}: {r}" if r and s == "fallback" else str(s)] += 1
            if s == "shrunk":
                d = t.refined[k] - t.nominal[k]
                ok = np.abs(d) > 0
                kept.extend(np.abs(t.commands[k] - t.nominal[k])[ok] / np.abs(d[ok]))
    its = np.concatenate([t.iterations for t in runs if t.iterations is not None])
    conv = np.concatenate([t.converged for t in runs if t.converged is not None])
    return {
        "counts": counts,
        "steps": int(its.size),
        "kept_when_shrunk": float(np.mean(kept)) if kept else float("nan"),
        "iterations_mean": float(its.mean()),
        "iterations_max": int(its.max()),
        "converged": float(conv.mean()),
    }


def refine_all(ctrl: KoopmanController, points: dict) -> np.ndarray:
    """``u_hat`` (N, 2) of ``ctrl`` at every evaluation point."""
    return np.array(
        [
            ctrl.refine(x, uo, t)
            for x, uo, t in zip(points["x"], points["u_o"], points["target"], strict=True)
        ]
    )


def band_at(ctrl: KoopmanController, points: dict) -> tuple[np.ndarray, np.ndarray]:
    """The trust layer's refinement ``u*`` and its band standard deviation (both (N, 2)) at
    every evaluation point (one layer step each)."""
    steps = [
        ctrl.layer_step(x, uo, t)
        for x, uo, t in zip(points["x"], points["u_o"], points["target"], strict=True)
    ]
    return np.array([s.refined for s in steps]), np.array([s.std for s in steps])


def fit(X, U, cfg: RobotStudyConfig) -> EDMDc:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # rank warnings show up in the numbers
        return EDMDc(dictionary(cfg)).fit(X, U)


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
    #: Seed of the expansions' ensemble band of this draw (None: unseeded).
    band_seed: np.random.SeedSequence | None = None


def run_draw(task: DrawTask) -> dict:
    """Fits the noisy model of one draw, runs the Noisy and Proposed controllers on every test
    trial and evaluates the input errors at the evaluation points."""
    cfg = task.cfg
    params = plant_params(cfg.plant, cfg.process_noise_std)
    ref = reference(cfg, params.hold)
    cases = test_cases(cfg, ref.start_pose)
    noise = paper_uniform(task.c, task.scale)
    Xn = add_noise(task.X, noise, rng=np.random.default_rng(task.noise_seed))
    noisy = fit(Xn, task.U, cfg)
    sens: dict[str, NoiseSensitivity] = {}
    requested: dict[str, str] = {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for est in cfg.estimators:
            s, used = sensitivity(noisy, noise, est, random_state=task.band_seed)
            requested[est] = used
            sens.setdefault(used, s)
    estimated = sens.get(ESTIMATED)
    c_noisy = controller(noisy, cfg, name="Noisy")
    u_noisy = refine_all(c_noisy, task.points)
    sel = noisy.selection_[: noisy.nx_]
    dk_true = noisy.koopman_operator_ - task.k_clean
    out = {
        "c": task.c,
        "draw": task.draw,
        "requested": requested,
        "trajectory_mse": {},
        "true": u_noisy - task.u_clean,
        "estimated": {},
        "dF_relative_error": {},
        "delta_koopman": {},
        "k_noisy": noisy.koopman_operator_,
        "paths": {},
        # The noise estimated from the noisy training data (x, y, theta std) and the truth.
        "noise_std_estimated": None if estimated is None else estimated.noise_.std.tolist(),
        "noise_std_true": np.sqrt(np.diag(noise.covariance)).tolist(),
        "decisions": {},
        "plain": {},
        # The trust layer's u* and band std at the evaluation points (the band's calibration).
        "refined": {},
        "band_std": {},
    }
    noisy_runs = run_trials(c_noisy, params, ref, cases)
    out["trajectory_mse"]["Noisy"] = [t.mse() for t in noisy_runs]
    out["decisions"]["Noisy"] = decisions(noisy_runs)
    out["paths"]["Noisy"] = noisy_runs[0].poses
    for used, s in sens.items():
        ctrl = controller(noisy, cfg, s, name=f"{PROPOSED} [{used}]")
        runs = run_trials(ctrl, params, ref, cases)
        out["trajectory_mse"][used] = [t.mse() for t in runs]
        out["decisions"][used] = decisions(runs)
        out["paths"][used] = runs[0].poses
        # The paper's plain correction: its own row, and the input-error estimate of Fig. 6.
        plain = controller(noisy, cfg, s, name=f"{PLAIN} [{used}]", trust=None)
        plain_runs = run_trials(plain, params, ref, cases)
        out["plain"][used] = [t.mse() for t in plain_runs]
        out["decisions"][f"{PLAIN} [{used}]"] = decisions(plain_runs)
        out["estimated"][used] = u_noisy - refine_all(plain, task.points)
        out["refined"][used], out["band_std"][used] = band_at(ctrl, task.points)
        out["delta_koopman"][used] = s.delta_koopman_
        out["dF_relative_error"][used] = float(
            np.linalg.norm(s.delta_koopman_[:, sel] - dk_true[:, sel])
            / np.linalg.norm(dk_true[:, sel])
        )
    return out


def estimator_order(name: str) -> tuple[int, str]:
    order = ("deconvolved", "second_order", "first_order")
    return (order.index(name) if name in order else len(order), name)
