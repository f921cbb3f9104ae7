#!/usr/bin/env bash
# Installs koopfast with its test extras and runs every test: the Rust core's tests, lints, and
# the Python suite. One release build of the Rust code serves the wheel and `cargo test`.
set -euo pipefail
cd "$(dirname "$0")/.."
python3 -m pip install --quiet --upgrade pip
python3 -m pip install --quiet ".[test]"
cargo fmt --all -- --check
cargo clippy --release --workspace --all-targets -- -D warnings
# The binding crate is named too, so that shared crates get the wheel's features (no second build).
cargo test --release -p koopfast -p koopfast-python
ruff check python tests benches
ruff format --check python tests benches
# The stubs match the binary, and the package type-checks against them.
python3 -m mypy.stubtest koopfast._core
python3 -m mypy
# Run from tests/ so that `import koopfast` is the installed wheel, not the source tree.
python3 -m pytest -q -p no:cacheprovider tests
