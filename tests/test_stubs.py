"""The type stubs of koopfast._core name exactly what the compiled module exports."""

import ast
from pathlib import Path

import koopfast
import koopfast._core as core

STUB = Path(koopfast.__file__).with_name("_core.pyi")
ALIASES = {"F64", "C128"}  # typing aliases defined only in the stub


def _stub_tree():
    return ast.parse(STUB.read_text())


def test_stub_ships_with_the_package():
    assert STUB.is_file()
    assert STUB.with_name("py.typed").is_file()


def test_module_level_names_match():
    tree = _stub_tree()
    stub = {n.name for n in tree.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
    real = {n for n in dir(core) if not n.startswith("_")}
    assert stub == real


def test_class_members_match():
    tree = _stub_tree()
    for node in tree.body:
        if not isinstance(node, ast.ClassDef) or not node.body:
            continue
        cls = getattr(core, node.name)
        if isinstance(cls, type) and issubclass(cls, BaseException):
            continue
        stub = {m.name for m in node.body if isinstance(m, ast.FunctionDef)} - {
            "__init__",
            "__new__",
        }
        real = {m for m in dir(cls) if not m.startswith("_")}
        assert stub == real, node.name
