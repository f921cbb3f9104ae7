#!/usr/bin/env bash
# Every test, as CI runs it (.ci/run calls exactly this):
#   1. cargo fmt; the wheel (scripts/wheel.sh): the one compilation of the Rust code, in release;
#   2. cargo test --release and clippy, on the same target/release artifacts (same profile and
#      features as the wheel: only the test harnesses and clippy's checks are new);
#   3. a fresh virtualenv with that wheel and its test and docs extras, and a PATH without cargo,
#      rustc or maturin: ruff, mypy, mypy.stubtest (the installed stubs against the installed
#      binary), pytest from tests/ (so that `import koopfast` is the installed wheel, not the
#      source tree), and the HTML docs (scripts/docs.sh, warnings as errors).
# Each step prints the elapsed time. KOOPFAST_TEST_VENV=DIR keeps the virtualenv in DIR.
set -euo pipefail
cd "$(dirname "$0")/.."
root=$PWD
start=$SECONDS
step() { echo "== [$((SECONDS - start)) s] $*"; }

step "cargo fmt"
cargo fmt --all -- --check
step "wheel and sdist (the one build of the Rust code)"
bash scripts/wheel.sh
wheel=$(ls dist/koopfast-*-abi3-manylinux*.whl)
step "cargo test (reuses the wheel's artifacts)"
# The binding crate is named too, so that shared crates get the wheel's features.
cargo test --release -p koopfast -p koopfast-python
step "cargo clippy"
cargo clippy --release --workspace --all-targets -- -D warnings

step "fresh virtualenv with $wheel[test,docs]"
if [ -n "${KOOPFAST_TEST_VENV:-}" ]; then
    venv=$KOOPFAST_TEST_VENV
    rm -rf "$venv"
else
    venv=$(mktemp -d "${TMPDIR:-/tmp}/koopfast-test-venv.XXXXXX")
    trap 'rm -rf "$venv"' EXIT
fi
python3 -m venv "$venv"
"$venv/bin/python" -m pip install --quiet --upgrade pip
"$venv/bin/python" -m pip install --quiet "$wheel[test,docs]"

# PATH without the Rust toolchain and maturin: the virtualenv first, then every directory of the
# current PATH that holds none of them (pyenv shims, ~/.cargo/bin and the like are dropped).
clean_path=$venv/bin
IFS=: read -ra dirs <<<"$PATH"
for d in "${dirs[@]}"; do
    [ -n "$d" ] && [ -d "$d" ] || continue
    [ -e "$d/cargo" ] || [ -e "$d/rustc" ] || [ -e "$d/maturin" ] && continue
    clean_path=$clean_path:$d
done
in_venv() { env PATH="$clean_path" VIRTUAL_ENV="$venv" "$@"; }
for tool in cargo rustc maturin; do
    if in_venv bash -c "command -v $tool" >/dev/null; then
        echo "test.sh: $tool is still on the test PATH ($clean_path)" >&2
        exit 1
    fi
done
if in_venv python -c 'import maturin' 2>/dev/null; then
    echo "test.sh: maturin is importable in the test virtualenv" >&2
    exit 1
fi

step "ruff, mypy, stubtest"
in_venv ruff check python tests benches docs/*.py
in_venv ruff format --check python tests benches docs/*.py
in_venv python -m mypy
# The installed stubs match the installed binary (run outside the source tree).
(cd "$venv" && in_venv python -m mypy.stubtest koopfast._core)

step "pytest against the installed wheel"
cd "$root/tests"
where=$(in_venv python -c 'import koopfast; print(koopfast.__file__)')
case $where in
    "$venv"/*) echo "import koopfast -> $where" ;;
    *) echo "test.sh: import koopfast resolves to $where, not the installed wheel" >&2; exit 1 ;;
esac
rc=0
in_venv python -m pytest -q -p no:cacheprovider . || rc=$?
if [ "$rc" -eq 5 ]; then
    echo "test.sh: pytest collected no tests (exit code 5): failing" >&2
    exit 1
elif [ "$rc" -ne 0 ]; then
    exit "$rc"
fi
cd "$root"

step "docs"
in_venv env PYTHON="$venv/bin/python" bash scripts/docs.sh
step "done"
