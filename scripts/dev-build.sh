#!/usr/bin/env bash
# Developer loop without pip: builds the extension in release mode and places it in the source
# tree, so `PYTHONPATH=python python3 -m pytest tests` tests this checkout. (CI and users install
# the wheel with pip instead; see scripts/test.sh.)
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release -p koopfast-python
target_dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
cp "$target_dir/release/lib_core.so" python/koopfast/_core.abi3.so
echo "built python/koopfast/_core.abi3.so; run: PYTHONPATH=python python3 -m pytest tests"
