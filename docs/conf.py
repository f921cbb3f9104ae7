"""Sphinx configuration of the koopfast documentation (scripts/docs.sh builds it).

Why Sphinx (autodoc + numpydoc + MyST) rather than mkdocs + mkdocstrings: koopfast's public
names include objects of the compiled module ``koopfast._core`` (the exception tree,
``memory_limit``, ``set_memory_limit``, the binary's ``__version__``), which a static reader
(griffe, behind mkdocstrings) cannot see; autodoc imports the installed package and reads the
real objects, their docstrings and their ``__text_signature__``. numpydoc renders the
numpy-style sections every docstring uses, and MyST reads the Markdown pages (the guide and
``method.md``, whose tables and formulas stay plain Markdown).

The API pages are generated here, at every build, from ``__all__`` of each public module, so a
name added to ``__all__`` is documented without editing the docs; ``docs/check_api.py`` then fails
the build if any of them has no entry in the built inventory.
"""

from __future__ import annotations

import importlib
import inspect
import sys
from pathlib import Path

import koopfast

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from api_modules import PUBLIC_MODULES  # noqa: E402

project = "koopfast"
author = "the koopfast authors"
copyright = "koopfast authors, MIT license"
release = version = koopfast.__version__

extensions = [
    "sphinx.ext.autodoc",
    "sphinx.ext.mathjax",
    "sphinx.ext.viewcode",
    "numpydoc",
    "myst_parser",
]
source_suffix = {".rst": "restructuredtext", ".md": "markdown"}
exclude_patterns = ["_build", "README.md"]
myst_enable_extensions = ["dollarmath", "amsmath", "colon_fence"]
myst_heading_anchors = 3

autodoc_member_order = "bysource"
autodoc_typehints = "none"  # the docstrings give types and shapes
numpydoc_show_class_members = False  # autodoc lists the members
numpydoc_class_members_toctree = False
numpydoc_attributes_as_param_list = True
numpydoc_xref_param_type = False

html_theme = "alabaster"
html_theme_options = {"description": "Koopman EDMDc with noise sensitivity, on a Rust core"}
html_static_path: list[str] = []


def _kind(obj) -> str:
    if inspect.isclass(obj):
        return "autoexception" if issubclass(obj, BaseException) else "autoclass"
    if inspect.isroutine(obj):
        return "autofunction"
    return "autodata"


def write_api_pages() -> None:
    """docs/api/<module>.rst for every public module, one entry per name of its ``__all__``."""
    out = HERE / "api"
    out.mkdir(exist_ok=True)
    pages = []
    for modname, blurb in PUBLIC_MODULES.items():
        mod = importlib.import_module(modname)
        lines = [modname, "=" * len(modname), "", blurb, "", f".. currentmodule:: {modname}", ""]
        for name in mod.__all__:
            directive = _kind(getattr(mod, name))
            lines += [f".. {directive}:: {name}"]
            if directive == "autoclass":  # with the fitted-attribute properties of base classes
                lines += ["   :members:", "   :inherited-members:", "   :show-inheritance:"]
            elif directive == "autoexception":
                lines += ["   :members:", "   :show-inheritance:"]
            lines += [""]
        (out / f"{modname}.rst").write_text("\n".join(lines))
        pages.append(modname)
    index = ["API reference", "=============", "", ".. toctree::", "   :maxdepth: 1", ""]
    index += [f"   {p}" for p in pages]
    (out / "index.rst").write_text("\n".join(index) + "\n")


write_api_pages()
