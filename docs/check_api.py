"""Fails (exit 1) unless every public name has an entry in the built API reference.

``python docs/check_api.py BUILD_DIR`` reads the inventory Sphinx wrote (``objects.inv``) and
checks: every name in ``__all__`` of every module of ``api_modules.PUBLIC_MODULES`` has an entry
and a docstring; every name of ``api_modules.REQUIRED`` that the package defines has an entry
(a required name the installed package does not define yet is reported, not failed: it arrives
with another branch, and from then on the ``__all__`` check covers it).
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

from sphinx.util.inventory import InventoryFile

sys.path.insert(0, str(Path(__file__).resolve().parent))
from api_modules import PUBLIC_MODULES, REQUIRED  # noqa: E402


def documented(build: Path) -> set[str]:
    with open(build / "objects.inv", "rb") as f:
        inv = InventoryFile.load(f, "", lambda base, uri: uri)
    return {name for kind, entries in inv.items() if kind.startswith("py:") for name in entries}


def resolve(qualname: str):
    """The object named ``a.b.C.m`` (longest importable module prefix, then attributes)."""
    parts = qualname.split(".")
    for i in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:i]))
        except ImportError:
            continue
        for attr in parts[i:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(qualname)


def main(build: Path) -> int:
    have = documented(build)
    problems, checked = [], 0
    for modname in PUBLIC_MODULES:
        mod = importlib.import_module(modname)
        for name in mod.__all__:
            qual, obj = f"{modname}.{name}", getattr(mod, name)
            checked += 1
            if qual not in have:
                problems.append(f"{qual} (in {modname}.__all__) has no API entry")
            elif not (inspect.getdoc(obj) or "").strip() and not _is_data(obj):
                problems.append(f"{qual} has no docstring")
    for qual in REQUIRED:
        try:
            resolve(qual)
        except (ImportError, AttributeError):
            print(f"check_api: {qual} is not defined by this koopfast yet: not checked")
            continue
        checked += 1
        if qual not in have:
            problems.append(f"{qual} (required by issue 18) has no API entry")
    for p in problems:
        print(f"check_api: {p}", file=sys.stderr)
    print(f"check_api: {checked} names checked, {len(problems)} problems")
    return 1 if problems else 0


def _is_data(obj) -> bool:
    return not (inspect.isclass(obj) or inspect.isroutine(obj) or inspect.ismodule(obj))


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
