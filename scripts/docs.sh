#!/usr/bin/env bash
# Builds the HTML documentation into docs/_build/html with Sphinx (autodoc + numpydoc + MyST;
# docs/conf.py says why Sphinx), warnings as errors, then checks that every public name has an
# API entry (docs/check_api.py).
#
# autodoc imports koopfast, so the interpreter must import a built koopfast: the installed wheel
# (CI: PYTHON=venv/bin/python, see scripts/test.sh), or the source tree after scripts/dev-build.sh
# (PYTHONPATH=python). The docs extra (pyproject.toml) is installed into that interpreter from
# PyPI when missing.
set -euo pipefail
cd "$(dirname "$0")/.."
py=${PYTHON:-python3}
if ! "$py" -c 'import koopfast' 2>/dev/null; then
    echo "docs.sh: $py cannot import koopfast: install the wheel (scripts/wheel.sh) or run" \
        "scripts/dev-build.sh and set PYTHONPATH=python" >&2
    exit 1
fi
deps=$("$py" -c 'import tomllib; print("\n".join(tomllib.load(open("pyproject.toml", "rb"))["project"]["optional-dependencies"]["docs"]))')
mapfile -t deps <<<"$deps"
if ! "$py" - "${deps[@]}" <<'PY'
import sys
from importlib.metadata import PackageNotFoundError, version

try:
    from packaging.requirements import Requirement
except ImportError:  # cannot check the versions: install
    sys.exit(1)

for spec in sys.argv[1:]:
    req = Requirement(spec)
    try:
        ok = req.specifier.contains(version(req.name), prereleases=True)
    except PackageNotFoundError:
        ok = False
    if not ok:
        sys.exit(1)
PY
then
    echo "docs.sh: installing the docs extra: ${deps[*]}"
    "$py" -m pip install --quiet "${deps[@]}"
fi
rm -rf docs/_build docs/api
"$py" -m sphinx -W --keep-going -q -b html docs docs/_build/html
"$py" docs/check_api.py docs/_build/html
echo "docs.sh: docs/_build/html/index.html"
