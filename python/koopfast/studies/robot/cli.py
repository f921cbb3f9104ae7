"""The command line of ``koopfast study robot``: its options and the configuration they give."""

from __future__ import annotations

import argparse
from dataclasses import replace
from typing import Any

from ...robot.reference import BUILTIN
from ..figures import require_matplotlib
from ..options import check_distinct, check_length, check_range, integer, parse_list
from .config import LIMITS, PLANTS, RobotStudyConfig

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
    parser.add_argument("--draws", type=integer, help="noise draws per level (default 10)")
    parser.add_argument("--trials", type=integer, help="test trials (default 10)")
    parser.add_argument(
        "--train-trials", type=integer, help="open-loop training trials (default 10)"
    )
    parser.add_argument(
        "--train-steps",
        type=integer,
        help="holds per open-loop training trial (default 300). Longer trials spread the "
        "training positions, which shrinks the noise-induced bias against the random part",
    )
    parser.add_argument("--horizon", type=integer, help="holds H of the Koopman layer (default 3)")
    parser.add_argument(
        "--trust-level",
        type=float,
        help="confidence level of the trust layer's band radius, in (0, 1) (default 0.95)",
    )
    parser.add_argument("--seed", type=integer, default=0, help="root seed (default 0)")
    parser.add_argument(
        "--workers", type=integer, default=1, help="local worker processes for the noise draws"
    )
    parser.add_argument("--quick", action="store_true", help="small grid (smoke run)")
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> RobotStudyConfig:
    """The configuration given by the command line; every option is checked against its bounds
    (:data:`LIMITS`) and raises ``StudyUsageError`` before any work."""
    L = LIMITS
    cfg = RobotStudyConfig.quick() if getattr(args, "quick", False) else RobotStudyConfig()
    check_range(args.seed, "--seed", *L["seed"])
    changes: dict = {"seed": int(args.seed)}
    for opt in ("plant", "reference"):
        if getattr(args, opt, None) is not None:
            changes[opt] = getattr(args, opt)
    if getattr(args, "noise", None) is not None:
        levels = parse_list(args.noise, float, "--noise")
        check_length(levels, "--noise", L["values"])
        for c in levels:
            check_range(c, "--noise: c", L["noise"][0], L["noise"][1], kind="a finite number")
        check_distinct(levels, "--noise")
        changes["noise_levels"] = levels
    for opt, key in (("draws", "n_draws"), ("trials", "n_test_trials"), ("horizon", "horizon")):
        val = getattr(args, opt, None)
        if val is not None:
            check_range(val, f"--{opt}", *L[opt])
            changes[key] = int(val)
    proto: dict[str, Any] = {}
    for opt, key in (("train_trials", "n_trials"), ("train_steps", "n_holds")):
        val = getattr(args, opt, None)
        if val is not None:
            check_range(val, f"--{opt.replace('_', '-')}", *L[opt])
            proto[key] = int(val)
    if proto:
        changes["protocol"] = replace(cfg.protocol, **proto)
    if getattr(args, "trust_level", None) is not None:
        changes["trust_level"] = float(args.trust_level)
    check_range(getattr(args, "workers", 1), "--workers", *L["workers"])
    if not getattr(args, "no_figures", False):
        require_matplotlib()
    cfg = replace(cfg, **changes)
    cfg.validate()
    return cfg
