"""The robot study's settings: the plants, the configuration (validated before any work), the
dictionary and the reference path."""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import Any

from ... import dictionary as kd
from ...robot.reference import BUILTIN, Reference
from ...robot.training import TrainingProtocol
from ...systems.rosbot import RosbotParams
from .. import StudyUsageError
from ..options import check_distinct, check_length, check_range, show

__all__ = ["LIMITS", "PLANTS", "RobotStudyConfig", "dictionary", "plant_params", "reference"]

#: bounds of the settings (inclusive; the command line's option in the key), which keep a run
#: within the memory and time a study can sensibly use
LIMITS: dict[str, Any] = {
    "values": 100,  # noise levels
    "noise": (0.0, 10.0),  # c, of max |reference|
    "draws": (2, 1000),  # at least 2: the decomposition needs two draws
    "trials": (1, 1000),  # test trials
    "train_trials": (1, 1000),
    "train_steps": (2, 100_000),  # holds per training trial
    "train_pairs": 2_000_000,  # training trials x holds
    "horizon": (1, 100),
    "iters": (1, 10_000),
    "seed": (0, 2**64 - 1),
    "workers": (1, 256),
    "draw_tasks": 10_000,  # noise levels x draws
}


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
    weights, rho, bounds, horizon, iters, trust_level : the Koopman layer (see
        ``KoopmanController``).
    estimators : tuple of str
        Estimators of the Proposed controller: ``"default"`` (NoiseSensitivity's default),
        named ones, and ``"estimated_noise"`` (deconvolved with the noise estimated from the
        training data, zero mean assumed); duplicates (the default *is* a named one) are run
        once.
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
    trust_level: float = 0.95
    estimators: tuple[str, ...] = ("default", "second_order", "estimated_noise")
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
        """Raises ``StudyUsageError`` naming the first bad setting and its bounds
        (:data:`LIMITS`)."""
        L = LIMITS
        if self.plant not in PLANTS:
            raise StudyUsageError(f"plant must be one of {', '.join(PLANTS)}, got {self.plant!r}")
        if self.reference not in BUILTIN:
            raise StudyUsageError(
                f"reference must be one of {', '.join(BUILTIN)}, got {self.reference!r}"
            )
        if not self.noise_levels or any(
            not (math.isfinite(c) and c >= 0) for c in self.noise_levels
        ):
            raise StudyUsageError(f"noise levels must be finite and >= 0, got {self.noise_levels}")
        check_length(self.noise_levels, "noise_levels", L["values"])
        for c in self.noise_levels:
            check_range(c, "noise level c", *L["noise"])
        check_distinct(self.noise_levels, "noise_levels")
        for what, low, key in (
            ("n_draws", 1, "draws"),  # 1 draw: no decomposition (the command line asks for 2)
            ("n_test_trials", 1, "trials"),
            ("horizon", 1, "horizon"),
            ("iters", 1, "iters"),
            ("seed", 0, "seed"),
        ):
            check_range(getattr(self, what), what, low, L[key][1])
        n_tasks = len(self.noise_levels) * self.n_draws
        if n_tasks > L["draw_tasks"]:
            raise StudyUsageError(
                f"--noise x --draws: {show(n_tasks)} noise draws, at most "
                f"{show(L['draw_tasks'])} are allowed"
            )
        pr = self.protocol
        check_range(pr.n_trials, "protocol.n_trials", 1, L["train_trials"][1])
        check_range(pr.n_holds, "protocol.n_holds", 1, L["train_steps"][1])
        if pr.n_trials * pr.n_holds > L["train_pairs"]:
            raise StudyUsageError(
                f"--train-trials x --train-steps: {show(pr.n_trials * pr.n_holds)} training "
                f"pairs, at most {show(L['train_pairs'])} are allowed"
            )
        if not (0.0 < self.trust_level < 1.0):
            raise StudyUsageError(f"trust_level must be in (0, 1), got {self.trust_level}")
        if not self.estimators:
            raise StudyUsageError("estimators must name at least one estimator")


def dictionary(cfg: RobotStudyConfig) -> kd.Dictionary:
    return kd.Trigonometric(angles=[2], multipliers=list(cfg.multipliers))


def reference(cfg: RobotStudyConfig, hold: float) -> Reference:
    build = BUILTIN[cfg.reference]
    if cfg.reference in ("semicircle", "figure_eight"):
        return build(cfg.period, dt=hold)
    return build(dt=hold)
