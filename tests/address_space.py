"""Runs Python code in a subprocess under an address-space limit (RLIMIT_AS), for the tests that
check that koopfast refuses or survives instead of aborting the interpreter (SIGABRT, which
Python cannot catch) under ``ulimit -v``."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import koopfast as kf
import pytest

#: Skips a test off Linux, where RLIMIT_AS means something else or nothing.
linux_only = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="RLIMIT_AS semantics are Linux's"
)

PRELUDE = "import resource\nresource.setrlimit(resource.RLIMIT_AS, ({limit}, {limit}))\n"


def run_limited(
    code: str,
    *args: str,
    limit: int = 1_500_000_000,
    env: dict[str, str] | None = None,
    timeout: float = 120,
) -> subprocess.CompletedProcess:
    """Runs ``code`` (with ``args`` as ``sys.argv[1:]``) in a fresh interpreter whose address
    space is limited to ``limit`` bytes before anything is imported, with this checkout's
    koopfast on the path and warnings ignored; asserts that it exited normally."""
    full_env = {**os.environ, **(env or {})}
    full_env["PYTHONPATH"] = os.pathsep.join(
        [str(Path(kf.__file__).resolve().parents[1]), os.environ.get("PYTHONPATH", "")]
    )
    r = subprocess.run(
        [sys.executable, "-W", "ignore", "-c", PRELUDE.format(limit=limit) + code, *args],
        env=full_env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert r.returncode == 0, f"rc {r.returncode} (SIGABRT is -6)\n{r.stdout}\n{r.stderr}"
    return r
