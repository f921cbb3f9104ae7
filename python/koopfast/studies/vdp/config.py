"""The Van der Pol study's grid and settings (validated before any work), and its trials."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from .. import StudyUsageError
from .trials import TrialSpec

__all__ = [
    "FULL_NOISE",
    "FULL_PAIRS",
    "FULL_TRIALS",
    "QUICK_NOISE",
    "QUICK_PAIRS",
    "QUICK_TRIALS",
    "StudyConfig",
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
    figures: bool = True
    extra: dict = field(default_factory=dict)

    def validate(self) -> None:
        """Raise :class:`StudyUsageError` on an invalid grid or setting."""
        if not self.pairs:
            raise StudyUsageError("--pairs: give at least one value")
        for M in self.pairs:
            if M < 2:
                raise StudyUsageError(f"--pairs: M must be an integer >= 2, got {M}")
        if not self.noise:
            raise StudyUsageError("--noise: give at least one value")
        for c in self.noise:
            if not (math.isfinite(c) and c > 0):
                raise StudyUsageError(f"--noise: c must be a finite number > 0, got {c:g}")
        if len(set(self.pairs)) != len(self.pairs) or len(set(self.noise)) != len(self.noise):
            raise StudyUsageError("--pairs/--noise: values must be distinct")
        if self.trials < 1:
            raise StudyUsageError(f"--trials must be >= 1, got {self.trials}")
        if self.seed < 0:
            raise StudyUsageError(f"--seed must be >= 0, got {self.seed}")
        if self.n_test < 1:
            raise StudyUsageError(f"--test-steps must be >= 1, got {self.n_test}")
        if self.n_samples < 0:
            raise StudyUsageError(f"--samples must be >= 0, got {self.n_samples}")
        if self.degree < 1:
            raise StudyUsageError(f"--degree must be >= 1, got {self.degree}")
        if self.n_blocks < 2:
            raise StudyUsageError(f"--blocks must be >= 2, got {self.n_blocks}")
        for M in self.pairs:
            if M < self.n_blocks:
                raise StudyUsageError(
                    f"--pairs: M must be >= --blocks ({self.n_blocks}), got {M}: every "
                    "jackknife block needs a pair"
                )
        if self.chunk_pairs is not None and self.chunk_pairs < max(1, self.n_blocks):
            raise StudyUsageError(
                f"--chunk-pairs must be >= --blocks ({self.n_blocks}), got {self.chunk_pairs}: "
                "each chunk splits its pairs into the jackknife blocks"
            )
        if not (math.isfinite(self.coverage_k) and self.coverage_k > 0):
            raise StudyUsageError(f"--band-k must be > 0, got {self.coverage_k}")


def trial_specs(cfg: StudyConfig) -> list[TrialSpec]:
    """The grid, M-major then c then trial."""
    return [
        TrialSpec(
            n_pairs=int(M),
            c=float(c),
            trial=t,
            seed=cfg.seed,
            n_test=cfg.n_test,
            n_samples=cfg.n_samples,
            degree=cfg.degree,
            chunk_pairs=cfg.chunk_pairs,
            coverage_k=cfg.coverage_k,
            n_blocks=cfg.n_blocks,
        )
        for M in cfg.pairs
        for c in cfg.noise
        for t in range(cfg.trials)
    ]
