"""The ``koopfast`` command line.

``koopfast study NAME --out DIR [options]`` runs one study of :mod:`koopfast.studies` (``vdp``,
``robot``); ``koopfast study all --out DIR`` runs every available study into ``DIR/NAME`` and
writes ``DIR/report.md`` linking their reports. Study modules are imported lazily: the options of
a study are only known once it is named. Bad input prints one line on stderr and exits with 2.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from . import __version__
from .studies import STUDIES, StudyNotAvailable, StudyUsageError, load_study
from .studies import report as rp
from .studies.options import check_out, integer, output_folder

__all__ = ["main"]

PROG = "koopfast"


class _Parser(argparse.ArgumentParser):
    """argparse with errors raised as :class:`StudyUsageError` (one line, exit code 2)."""

    def error(self, message: str):
        raise StudyUsageError(f"{self.prog}: {message}")


def _top_parser() -> _Parser:
    p = _Parser(prog=PROG, description="koopfast: Koopman EDMDc with noise sensitivity.")
    p.add_argument("--version", action="version", version=f"koopfast {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    s = sub.add_parser(
        "study",
        help="run one of the paper's studies and write a report",
        description="Run a study: " + ", ".join([*STUDIES, "all"]) + ". "
        "`koopfast study NAME --help` lists its options.",
    )
    s.add_argument("name", metavar="NAME", help=f"one of {', '.join([*STUDIES, 'all'])}")
    s.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    return p


def _study_parser(name: str, mod) -> _Parser:
    p = _Parser(prog=f"{PROG} study {name}", description=(mod.__doc__ or "").strip().split("\n")[0])
    mod.add_arguments(p)
    return p


def _all_parser() -> _Parser:
    p = _Parser(
        prog=f"{PROG} study all",
        description="Run every available study into DIR/NAME and write DIR/report.md.",
    )
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--quick", action="store_true", help="small grids (smoke run)")
    p.add_argument("--seed", type=integer, help="root seed passed to every study")
    p.add_argument("--workers", type=integer, help="local worker processes passed to every study")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler passed to every study")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def _options_of(parser: argparse.ArgumentParser) -> set[str]:
    return {o for a in parser._actions for o in a.option_strings}


def _run_all(argv: Sequence[str]) -> int:
    args = _all_parser().parse_args(argv)
    top = check_out(args.out)
    shared = {
        "--quick": args.quick,
        "--no-progress": args.no_progress,
        "--seed": args.seed,
        "--workers": args.workers,
        "--scheduler": args.scheduler,
    }
    # Load and validate every study's arguments before running any of them.
    plan, skipped = [], {}
    for name in STUDIES:
        try:
            mod = load_study(name)
        except StudyNotAvailable as e:
            print(f"{PROG} study all: skipping {name}: {e}", file=sys.stderr)
            skipped[name] = str(e)
            continue
        parser = _study_parser(name, mod)
        known = _options_of(parser)
        sub_argv = ["--out", str(top / name)]
        for opt, val in shared.items():
            if val is None or val is False or opt not in known:
                continue
            sub_argv += [opt] if val is True else [opt, str(val)]
        sub_args = parser.parse_args(sub_argv)
        sub_args.command_line = f"{PROG} study {name} " + shlex.join(sub_argv)
        check = getattr(mod, "config_from_args", None)
        if callable(check):
            check(sub_args)  # every study's options are checked before any study runs
        plan.append((name, mod, sub_args))
    top = output_folder(top)
    (top / "report.md").unlink(missing_ok=True)
    codes = {}
    for name, mod, sub_args in plan:
        print(f"== {name} ==", file=sys.stderr)
        codes[name] = int(mod.main(sub_args) or 0)
    lines = ["# koopfast studies\n", f"Command: `{PROG} study all {shlex.join(argv)}`\n"]
    for name in STUDIES:
        if name in codes:
            rep = Path(name) / "report.md"
            ok = codes[name] == 0 and (top / rep).exists()
            status = "" if ok else f" (exit code {codes[name]}; the report may be missing)"
            lines.append(f"- [{name}]({rep.as_posix()}){status}")
        else:
            lines.append(f"- {name}: skipped ({skipped.get(name, 'not run')})")
    rp.atomic_write_text(top / "report.md", "\n".join(lines) + "\n")
    print(f"report: {top / 'report.md'}")
    return max(codes.values(), default=0)


def _run(argv: list[str]) -> int:
    top = _top_parser()
    args = top.parse_args(argv)
    if args.command is None:
        top.print_help(sys.stderr)
        return 2
    if args.name == "all":
        return _run_all(args.rest)
    try:
        mod = load_study(args.name)
    except StudyNotAvailable as e:
        raise StudyUsageError(f"{PROG} study {args.name}: {e}") from None
    parser = _study_parser(args.name, mod)
    sub_args = parser.parse_args(args.rest)
    sub_args.command_line = f"{PROG} study {args.name} " + shlex.join(args.rest)
    return int(mod.main(sub_args) or 0)


def _on_sigterm(signum, frame):
    raise KeyboardInterrupt("terminated (SIGTERM)")


def _terminate_as_interrupt():
    """SIGTERM raises ``KeyboardInterrupt`` in the main thread, so that ``kill -TERM`` unwinds
    like Ctrl-C: the study's process pool stops its workers instead of leaving them orphaned.
    Returns the previous handler (None off the main thread, where no handler can be set)."""
    try:
        return signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:  # not the main thread
        return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``koopfast`` console script and of ``python -m koopfast``.

    Parameters
    ----------
    argv : list of str, optional
        Arguments without the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 success, 2 bad input (one line on stderr), 130 interrupted.
    """
    argv = list(sys.argv[1:] if argv is None else argv)
    previous = _terminate_as_interrupt()
    try:
        return _run(argv)
    except StudyUsageError as e:
        msg = str(e).strip().replace("\n", " ")
        print(msg if msg.startswith(PROG) else f"{PROG}: error: {msg}", file=sys.stderr)
        return 2
    except SystemExit as e:  # --help / --version
        return e.code if isinstance(e.code, int) else 0
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted; no complete results were written", file=sys.stderr)
        return 130
    except BrokenPipeError:  # pragma: no cover - e.g. piped into head
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
