"""The command line of ``koopfast study robot``: its options and the configuration they give."""

from __future__ import annotations

import argparse
import math
from dataclasses import replace
from typing import Any

from ...robot.reference import BUILTIN
from .. import StudyUsageError
from ..figures import require_matplotlib
from ..options import parse_list
from .config import PLANTS, RobotStudyConfig

__all__ = ["add_arguments", "config_from_args"]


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
        levels = parse_list(args.noise, float, "--noise")
        if any(not (math.isfinite(c) and c >= 0) for c in levels):
            raise StudyUsageError(
                f"--noise: levels must be finite numbers >= 0, got {args.noise!r}"
            )
        changes["noise_levels"] = levels
    for opt, key, least in (
        ("draws", "n_draws", 2),
        ("trials", "n_test_trials", 1),
        ("horizon", "horizon", 1),
    ):
        val = getattr(args, opt, None)
        if val is not None:
            if val < least:
                raise StudyUsageError(f"--{opt} must be >= {least}, got {val}")
            changes[key] = int(val)
    proto: dict[str, Any] = {}
    for opt, key, least in (("train_trials", "n_trials", 1), ("train_steps", "n_holds", 2)):
        val = getattr(args, opt, None)
        if val is not None:
            if val < least:
                raise StudyUsageError(f"--{opt.replace('_', '-')} must be >= {least}, got {val}")
            proto[key] = int(val)
    if proto:
        changes["protocol"] = replace(cfg.protocol, **proto)
    if getattr(args, "workers", 1) < 1:
        raise StudyUsageError(f"--workers must be >= 1, got {args.workers}")
    if not getattr(args, "no_figures", False):
        require_matplotlib()
    cfg = replace(cfg, **changes)
    cfg.validate()
    return cfg
