"""The type stubs of koopfast._core name exactly what the compiled module exports, with the same
signatures (parameter names, kinds and defaults)."""

import ast
import inspect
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


def _stub_parameters(fn: ast.FunctionDef, drop_first: bool) -> list[tuple[str, str, object]]:
    """``(name, kind, default)`` of a stub function's parameters, in order (``default`` is
    ``inspect.Parameter.empty`` without one, ``...`` for an elided one)."""
    a = fn.args
    P = inspect.Parameter
    positional = [(p, P.POSITIONAL_ONLY) for p in a.posonlyargs] + [
        (p, P.POSITIONAL_OR_KEYWORD) for p in a.args
    ]
    defaults = [P.empty] * (len(positional) - len(a.defaults)) + list(a.defaults)
    out = [(p.arg, kind, d) for (p, kind), d in zip(positional, defaults, strict=True)]
    if a.vararg:
        out.append((a.vararg.arg, P.VAR_POSITIONAL, P.empty))
    out += [
        (p.arg, P.KEYWORD_ONLY, P.empty if d is None else d)
        for p, d in zip(a.kwonlyargs, a.kw_defaults, strict=True)
    ]
    if a.kwarg:
        out.append((a.kwarg.arg, P.VAR_KEYWORD, P.empty))
    if drop_first:
        out = out[1:]
    return [
        (n, str(k), d if d is P.empty else ast.literal_eval(d) if not _elided(d) else ...)
        for n, k, d in out
    ]


def _elided(node) -> bool:
    return isinstance(node, ast.Constant) and node.value is Ellipsis


def _runtime_parameters(obj, drop_first: bool) -> list[tuple[str, str, object]]:
    params = list(inspect.signature(obj).parameters.values())
    if drop_first and params and params[0].name in ("self", "cls"):
        params = params[1:]
    return [(p.name, str(p.kind), p.default) for p in params]


def _same(stub, real) -> bool:
    """Names and kinds equal; defaults equal where the stub writes one (``...`` only says there
    is one)."""
    if [(n, k) for n, k, _ in stub] != [(n, k) for n, k, _ in real]:
        return False
    empty = inspect.Parameter.empty
    return all(
        (s is empty) == (r is empty) and (s is empty or s is ... or s == r)
        for (_, _, s), (_, _, r) in zip(stub, real, strict=True)
    )


def _signatures():
    """``(label, stub parameters, binary parameters)`` of every function and method the stub
    declares (properties, dunder methods other than ``__new__`` and exceptions left out)."""
    for node in _stub_tree().body:
        if isinstance(node, ast.FunctionDef):
            fn = getattr(core, node.name)
            yield node.name, _stub_parameters(node, False), _runtime_parameters(fn, False)
        if not isinstance(node, ast.ClassDef):
            continue
        cls = getattr(core, node.name)
        if isinstance(cls, type) and issubclass(cls, BaseException):
            continue
        for m in node.body:
            if not isinstance(m, ast.FunctionDef):
                continue
            decorators = {d.id for d in m.decorator_list if isinstance(d, ast.Name)}
            if "property" in decorators or (m.name.startswith("__") and m.name != "__new__"):
                continue
            label = f"{node.name}.{m.name}"
            if m.name == "__new__":
                yield label, _stub_parameters(m, True), _runtime_parameters(cls, False)
            elif "staticmethod" in decorators:
                real = _runtime_parameters(getattr(cls, m.name), False)
                yield label, _stub_parameters(m, False), real
            else:
                real = _runtime_parameters(getattr(cls, m.name), True)
                stub = [p for p in _stub_parameters(m, True) if p[1] != "POSITIONAL_ONLY"] or []
                # The binary marks `self` positional-only; compare the parameters after it.
                yield label, stub, [p for p in real if p[1] != "POSITIONAL_ONLY"]


def test_signatures_match_the_binary():
    """Parameter names, kinds and defaults of every stubbed function and method against the
    compiled module's ``__text_signature__`` (what ``inspect.signature`` reads)."""
    checked, wrong = 0, []
    for label, stub, real in _signatures():
        checked += 1
        if not _same(stub, real):
            wrong.append(f"{label}: stub {stub} vs binary {real}")
    assert not wrong, "\n".join(wrong)
    assert checked > 50  # the walk reached the methods, not only the module functions


def test_the_signature_check_sees_a_wrong_default():
    """The comparison itself fails on a changed default, a renamed or reordered parameter."""
    fn = ast.parse("def f(self, a, b=24): ...").body[0]
    real = [("a", "POSITIONAL_OR_KEYWORD", inspect.Parameter.empty)]
    real.append(("b", "POSITIONAL_OR_KEYWORD", 24))
    assert _same(_stub_parameters(fn, True), real)
    assert not _same(_stub_parameters(fn, True), [real[0], ("b", real[1][1], 25)])
    assert not _same(_stub_parameters(fn, True), [real[1], real[0]])
    assert not _same(_stub_parameters(fn, True), [real[0], ("c", real[1][1], 24)])
