"""One version everywhere: ``koopfast.__version__`` (the binary's, from the Cargo workspace), the
installed distribution's metadata (what maturin wrote into the wheel), ``koopfast --version`` and
the newest entry of CHANGELOG.md."""

from __future__ import annotations

import importlib.metadata as md
import re
import subprocess
import sys
from pathlib import Path

import koopfast
import pytest
from koopfast.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _installed_distribution() -> md.Distribution | None:
    """The distribution that provides the imported koopfast, or None for a source-tree import
    (``PYTHONPATH=python`` after scripts/dev.sh), whose metadata, if any, is another copy's."""
    try:
        dist = md.distribution("koopfast")
    except md.PackageNotFoundError:
        return None
    init = Path(str(dist.locate_file("koopfast/__init__.py"))).resolve()
    return dist if init == Path(koopfast.__file__).resolve() else None


def test_version_is_the_binarys():
    assert koopfast.__version__ == koopfast._core.__version__
    assert re.fullmatch(r"\d+\.\d+\.\d+([.-]?\w+)*", koopfast.__version__)


def test_version_matches_the_wheel_metadata():
    dist = _installed_distribution()
    if dist is None:
        pytest.skip("koopfast is imported from the source tree, not from an installed wheel")
    assert dist.version == koopfast.__version__
    # The console script the wheel installs is the CLI's main.
    (ep,) = [e for e in dist.entry_points if e.group == "console_scripts" and e.name == "koopfast"]
    assert ep.value == "koopfast.cli:main"
    script = Path(sys.executable).with_name("koopfast")
    if script.is_file():  # the wheel's console script, in the environment's bin folder
        out = subprocess.run([str(script), "--version"], capture_output=True, text=True, check=True)
        assert out.stdout.strip() == f"koopfast {dist.version}"


def test_cli_version(capsys):
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"koopfast {koopfast.__version__}"


def test_python_m_koopfast_version():
    out = subprocess.run(
        [sys.executable, "-m", "koopfast", "--version"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert out.stdout.strip() == f"koopfast {koopfast.__version__}"


def test_changelog_names_the_version():
    text = (ROOT / "CHANGELOG.md").read_text()
    headings = re.findall(r"^## \[?(\d+\.\d+\.\d+[^\]\s]*)\]?", text, flags=re.M)
    assert headings, "CHANGELOG.md has no '## X.Y.Z' entry"
    assert headings[0] == koopfast.__version__
