"""The Van der Pol study's grid and settings (validated before any work), and its trials."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from .. import StudyUsageError
from ..options import check_distinct, check_length, check_range, show
from .trials import TrialSpec, noise_key

__all__ = [
    "FULL_NOISE",
    "FULL_PAIRS",
    "FULL_TRIALS",
    "QUICK_NOISE",
    "QUICK_PAIRS",
    "QUICK_TRIALS",
    "LIMITS",
    "StudyConfig",
    "misspecification_cell",
    "trial_specs",
]

#: the paper's grid
FULL_PAIRS = (2000, 10000, 20000, 200000)
FULL_NOISE = (0.1, 0.2, 0.4)
FULL_TRIALS = 5
#: ``--quick``
QUICK_PAIRS = (500, 2000)
QUICK_NOISE = (0.1, 0.4)
QUICK_TRIALS = 2

#: bounds of the settings (inclusive): they keep one run within memory and time a study can
#: sensibly use (a trial holds about 10 float64 arrays of M rows, the results keep about 17
#: numbers per test step and trial)
LIMITS: dict[str, Any] = {
    "values": 100,  # values in --pairs, in --noise
    "pairs": (2, 2_000_000),  # M, 10x the paper's largest
    "noise": (1e-6, 10.0),  # c, of |x(0)|
    "trials": (1, 1000),
    "seed": (0, 2**64 - 1),
    "test_steps": (1, 100_000),
    "samples": (0, 1000),
    "degree": (1, 10),
    "blocks": (2, 1000),
    "chunk_pairs": (1, 2_000_000),
    "band_k": (1e-3, 100.0),
    "grid_trials": 10_000,  # len(pairs) x len(noise) x trials
    "grid_test_steps": 2_000_000,  # grid trials x test steps
    "workers": (1, 256),
    "connect_timeout": (0.1, 3600.0),
}


@dataclass
class StudyConfig:
    """The grid and settings of one study run (see the package docstring)."""

    pairs: tuple[int, ...] = FULL_PAIRS
    noise: tuple[float, ...] = FULL_NOISE
    trials: int = FULL_TRIALS
    seed: int = 0
    n_test: int = 50
    n_samples: int = 32
    degree: int = 3
    chunk_pairs: int | None = None
    coverage_k: float = 2.0
    n_blocks: int = 20
    #: the misspecification table's cells: "one" (the largest M at the c nearest 0.2), "all",
    #: or "none"
    misspecification: str = "one"
    figures: bool = True
    extra: dict = field(default_factory=dict)

    def validate(self) -> None:
        """Raise :class:`StudyUsageError` on an invalid grid or setting, naming the option and
        its bounds (:data:`LIMITS`), before any work or allocation."""
        L = LIMITS
        check_length(self.pairs, "--pairs", L["values"])
        for M in self.pairs:
            check_range(M, "--pairs: M", L["pairs"][0], L["pairs"][1], kind="an integer")
            if M != int(M):
                raise StudyUsageError(f"--pairs: M must be an integer, got {M!r}")
        check_distinct(self.pairs, "--pairs")
        check_length(self.noise, "--noise", L["values"])
        for c in self.noise:
            if not (math.isfinite(c) and c > 0):
                raise StudyUsageError(f"--noise: c must be a finite number > 0, got {show(c)}")
            check_range(c, "--noise: c", L["noise"][0], L["noise"][1], kind="a finite number")
        check_distinct(self.noise, "--noise")
        keys: dict[int, float] = {}
        for c in self.noise:  # the noise levels' streams must differ (trials.noise_key)
            other = keys.setdefault(noise_key(c), c)
            if other != c:
                raise StudyUsageError(
                    f"--noise: {other!r} and {c!r} differ by less than 1e-9, so they would share "
                    "their noise draws"
                )
        check_range(self.trials, "--trials", *L["trials"])
        check_range(self.seed, "--seed", *L["seed"])
        check_range(self.n_test, "--test-steps", *L["test_steps"])
        check_range(self.n_samples, "--samples", *L["samples"])
        check_range(self.degree, "degree", *L["degree"])
        check_range(self.n_blocks, "--blocks", *L["blocks"])
        for M in self.pairs:
            if M < self.n_blocks:
                raise StudyUsageError(
                    f"--pairs: M must be >= --blocks ({self.n_blocks}), got {M}: every "
                    "jackknife block needs a pair"
                )
        if self.chunk_pairs is not None:
            check_range(self.chunk_pairs, "--chunk-pairs", *L["chunk_pairs"])
            if self.chunk_pairs < self.n_blocks:
                raise StudyUsageError(
                    f"--chunk-pairs must be >= --blocks ({self.n_blocks}), got "
                    f"{self.chunk_pairs}: each chunk splits its pairs into the jackknife blocks"
                )
        if not (math.isfinite(self.coverage_k) and self.coverage_k > 0):
            raise StudyUsageError(f"--band-k must be > 0, got {show(self.coverage_k)}")
        check_range(self.coverage_k, "--band-k", *L["band_k"])
        if self.misspecification not in ("one", "all", "none"):
            raise StudyUsageError(
                f"--misspecification must be one, all or none, got {show(self.misspecification)}"
            )
        n_trials = len(self.pairs) * len(self.noise) * self.trials
        if n_trials > L["grid_trials"]:
            raise StudyUsageError(
                f"--pairs x --noise x --trials: the grid has {show(n_trials)} trials, at most "
                f"{show(L['grid_trials'])} are allowed"
            )
        if n_trials * self.n_test > L["grid_test_steps"]:
            raise StudyUsageError(
                f"--test-steps: the grid stores {show(n_trials * self.n_test)} test steps "
                f"(trials x test steps), at most {show(L['grid_test_steps'])} are allowed"
            )


def misspecification_cell(cfg: StudyConfig) -> tuple[int, float]:
    """The (M, c) of the misspecification table for ``misspecification="one"``: the largest M
    at the noise level nearest 0.2 (the issue's setting)."""
    return int(max(cfg.pairs)), float(min(cfg.noise, key=lambda c: (abs(c - 0.2), c)))


def _misspecified(cfg: StudyConfig, M, c) -> bool:
    if cfg.misspecification == "all":
        return True
    return cfg.misspecification == "one" and (int(M), float(c)) == misspecification_cell(cfg)


def trial_specs(cfg: StudyConfig) -> list[TrialSpec]:
    """The grid, M-major then c then trial."""
    return [
        TrialSpec(
            config=cfg,
            n_pairs=int(M),
            c=float(c),
            trial=t,
            misspecification=_misspecified(cfg, M, c),
        )
        for M in cfg.pairs
        for c in cfg.noise
        for t in range(cfg.trials)
    ]
