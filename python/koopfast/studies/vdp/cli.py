"""The command line of ``koopfast study vdp``: its options and the configuration they give."""

from __future__ import annotations

import argparse
import os

from ..figures import require_matplotlib
from ..options import check_range, integer, number, parse_list
from .config import (
    FULL_NOISE,
    FULL_PAIRS,
    FULL_TRIALS,
    LIMITS,
    QUICK_NOISE,
    QUICK_PAIRS,
    QUICK_TRIALS,
    StudyConfig,
)

__all__ = ["add_arguments", "config_from_args"]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``koopfast study vdp``."""
    parser.add_argument("--out", required=True, help="output folder (created if needed)")
    parser.add_argument(
        "--pairs", help="training pairs M, comma-separated (default 2000,10000,20000,200000)"
    )
    parser.add_argument("--noise", help="noise levels c, comma-separated (default 0.1,0.2,0.4)")
    parser.add_argument("--trials", type=integer, help="trials per (M, c) (default 5)")
    parser.add_argument("--seed", type=integer, default=0, help="root seed (default 0)")
    parser.add_argument(
        "--workers",
        type=integer,
        default=min(2, os.cpu_count() or 1),
        help="local worker processes, 1 = in-process (default min(2, cpu count))",
    )
    parser.add_argument(
        "--scheduler",
        metavar="ADDRESS",
        help="run on the Dask cluster of this scheduler (e.g. tcp://127.0.0.1:8786)",
    )
    parser.add_argument(
        "--connect-timeout",
        type=number,
        default=10.0,
        help="seconds to wait for the Dask scheduler (default 10)",
    )
    parser.add_argument(
        "--chunk-pairs",
        type=integer,
        metavar="N",
        help="fit K from chunks of N pairs accumulated separately and merged",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="small grid for smoke runs (M 500,2000; c 0.1,0.4; 2 trials)",
    )
    parser.add_argument("--test-steps", type=integer, default=50, help="test steps (default 50)")
    parser.add_argument(
        "--samples", type=integer, default=32, help="second-order ensemble draws (default 32)"
    )
    parser.add_argument(
        "--blocks",
        type=integer,
        default=20,
        help="jackknife blocks of the deconvolved estimator's band (default 20)",
    )
    parser.add_argument(
        "--band-k", type=number, default=2.0, help="band half-width in std (default 2)"
    )
    parser.add_argument(
        "--misspecification",
        choices=("one", "all", "none"),
        default="one",
        help="cells of the misspecified-noise table: one (largest M, c nearest 0.2; default), "
        "all, none",
    )
    parser.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def config_from_args(args: argparse.Namespace) -> StudyConfig:
    """Resolve defaults (explicit option > --quick > full grid) and validate every option
    (bounds: :data:`LIMITS`); raises :class:`StudyUsageError` before any work."""
    if getattr(args, "scheduler", None):
        from ..executors import check_scheduler_address

        check_scheduler_address(args.scheduler)
    pairs = (
        parse_list(args.pairs, int, "--pairs")
        if args.pairs is not None
        else (QUICK_PAIRS if args.quick else FULL_PAIRS)
    )
    noise = (
        parse_list(args.noise, float, "--noise")
        if args.noise is not None
        else (QUICK_NOISE if args.quick else FULL_NOISE)
    )
    trials = (
        args.trials if args.trials is not None else (QUICK_TRIALS if args.quick else FULL_TRIALS)
    )
    cfg = StudyConfig(
        pairs=tuple(pairs),
        noise=tuple(noise),
        trials=trials,
        seed=args.seed,
        n_test=args.test_steps,
        n_samples=args.samples,
        chunk_pairs=args.chunk_pairs,
        coverage_k=args.band_k,
        n_blocks=args.blocks,
        misspecification=args.misspecification,
        figures=not args.no_figures,
    )
    cfg.validate()
    check_range(args.workers, "--workers", *LIMITS["workers"])
    check_range(args.connect_timeout, "--connect-timeout", *LIMITS["connect_timeout"])
    if cfg.figures:
        require_matplotlib()
    return cfg
