#!/usr/bin/env bash
# Builds the release wheel (abi3: one wheel for CPython >= 3.10; manylinux, tagged by maturin's
# auditwheel check for the glibc symbols the library uses) and the sdist into dist/.
#
# maturin builds with cargo's release profile into target/release, the same artifacts that
# `cargo test --release -p koopfast -p koopfast-python` uses: in CI the Rust code is compiled
# once, here, and the tests only add their harnesses. maturin and patchelf (which maturin's
# auditwheel repair needs to graft any external shared library) come from PyPI when missing.
# The sdist is checked for what a build from it needs (without building it a second time): every
# tracked file of the Rust workspace and the package, and a workspace that resolves offline to
# Cargo.lock's crate versions.
set -euo pipefail
cd "$(dirname "$0")/.."

maturin_ok() {  # the build-system's requirement of pyproject.toml: maturin>=1.9,<2
    "$1" --version 2>/dev/null | python3 -c '
import re, sys
m = re.search(r"(\d+)\.(\d+)", sys.stdin.read())
sys.exit(0 if m and (1, 9) <= (int(m[1]), int(m[2])) < (2, 0) else 1)'
}
if command -v maturin >/dev/null && maturin_ok maturin && command -v patchelf >/dev/null; then
    maturin=maturin
else
    tools=target/wheel-tools   # a private virtualenv, kept between runs, removed by cargo clean
    if ! { [ -x "$tools/bin/maturin" ] && maturin_ok "$tools/bin/maturin" && [ -x "$tools/bin/patchelf" ]; }; then
        echo "wheel.sh: installing maturin and patchelf from PyPI into $tools"
        rm -rf "$tools"
        python3 -m venv "$tools"
        "$tools/bin/python" -m pip install --quiet --upgrade pip
        "$tools/bin/python" -m pip install --quiet "maturin[patchelf]>=1.9,<2"
    fi
    maturin=$tools/bin/maturin
    export PATH="$PWD/$tools/bin:$PATH"   # maturin finds patchelf on PATH
fi

rm -f dist/koopfast-*.whl dist/koopfast-*.tar.gz
"$maturin" build --release --locked --out dist
"$maturin" sdist --out dist

# The artefacts are what the name promises.
shopt -s nullglob
wheels=(dist/koopfast-*-abi3-manylinux*.whl)
sdists=(dist/koopfast-*.tar.gz)
if [ ${#wheels[@]} -ne 1 ] || [ ${#sdists[@]} -ne 1 ]; then
    echo "wheel.sh: expected one dist/koopfast-*-abi3-manylinux*.whl and one sdist, got:" >&2
    ls -l dist >&2
    exit 1
fi
python3 - "${wheels[0]}" "${sdists[0]}" <<'PY'
import sys, tarfile, zipfile

wheel, sdist = sys.argv[1:]
names = set(zipfile.ZipFile(wheel).namelist())
need = {"koopfast/_core.abi3.so", "koopfast/_core.pyi", "koopfast/py.typed", "koopfast/__init__.py"}
missing = need - names
assert not missing, f"{wheel} lacks {sorted(missing)}"
top = tarfile.open(sdist).getnames()[0].split("/")[0]
members = {n.split("/", 1)[1] for n in tarfile.open(sdist).getnames() if "/" in n}
need = {"pyproject.toml", "Cargo.toml", "Cargo.lock", "rust/python/Cargo.toml",
        "rust/core/src/lib.rs", "python/koopfast/__init__.py", "python/koopfast/_core.pyi",
        "README.md", "LICENSE"}
missing = need - members
assert not missing, f"{sdist} lacks {sorted(missing)}"
# Every tracked file of the Rust workspace and the package (the vendored GEMM patch included)
# is in the sdist: a build from it (pip on a platform without a wheel) has nothing else.
import subprocess
tracked = subprocess.run(
    ["git", "ls-files", "Cargo.toml", "Cargo.lock", "pyproject.toml", "rust", "python"],
    capture_output=True, text=True,
)
if tracked.returncode == 0:
    missing = set(tracked.stdout.split()) - members
    assert not missing, f"{sdist} lacks tracked files {sorted(missing)}"
print(f"wheel.sh: {wheel} ({len(names)} files), {sdist} ({len(members)} files)")
PY

# The sdist's Cargo workspace resolves (members, the [patch] path) to the crate versions of
# Cargo.lock: maturin drops the benches member, so its lock loses packages but must not gain or
# change any. Offline: the build above fetched every crate.
sdist_dir=$(mktemp -d "${TMPDIR:-/tmp}/koopfast-sdist.XXXXXX")
trap 'rm -rf "$sdist_dir"' EXIT
tar xzf "${sdists[0]}" -C "$sdist_dir"
(cd "$sdist_dir"/koopfast-* && cargo metadata --offline --format-version 1 >/dev/null)
python3 - Cargo.lock "$sdist_dir"/koopfast-*/Cargo.lock <<'PY'
import re, sys

def packages(path):
    text = open(path).read()
    return set(re.findall(r'^name = "([^"]+)"\nversion = "([^"]+)"', text, flags=re.M))

ours, theirs = (packages(p) for p in sys.argv[1:])
extra = theirs - ours
assert not extra, f"the sdist resolves crates that Cargo.lock does not pin: {sorted(extra)}"
print(f"wheel.sh: the sdist's workspace resolves to {len(theirs)} of Cargo.lock's {len(ours)} crates")
PY
