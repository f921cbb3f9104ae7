"""The paper's studies as one-command reports (``koopfast study NAME --out DIR``).

Each study is a module of this package exposing

* ``add_arguments(parser)`` -- adds its options to an ``argparse.ArgumentParser``
  (``--out`` included);
* ``main(args) -> int`` -- validates ``args`` (raising :class:`StudyUsageError` before any work
  on bad input), runs the study, writes its folder and returns an exit code;
* optionally ``config_from_args(args)`` -- the validation alone: ``koopfast study all`` calls it
  for every study before running any of them.

Shared by the studies: :mod:`.executors` (where tasks run), :mod:`.figures` (matplotlib),
:mod:`.report` (files and tables) and :mod:`.options` (parsing and bounds of the options).

Study modules are imported lazily by :func:`load_study`, so a study with missing optional
dependencies (or not written yet) does not break the others.
"""

from __future__ import annotations

import importlib
from types import ModuleType

__all__ = ["STUDIES", "StudyNotAvailable", "StudyUsageError", "load_study"]

#: study name -> module path
STUDIES: dict[str, str] = {
    "vdp": "koopfast.studies.vdp",
    "robot": "koopfast.studies.robot",
}


class StudyUsageError(ValueError):
    """Bad input to a study (invalid grid, unwritable output folder, bad scheduler address...).

    The command line prints its message as one line on stderr and exits with code 2.
    """


class StudyNotAvailable(ImportError):
    """The study's module does not exist (yet) or cannot be imported."""


def load_study(name: str) -> ModuleType:
    """Import the module of study ``name`` and check it has ``add_arguments`` and ``main``.

    Raises
    ------
    StudyNotAvailable
        Unknown name, module missing, module failing to import, or incomplete interface.
    """
    if name not in STUDIES:
        raise StudyNotAvailable(f"unknown study {name!r}; known studies: {', '.join(STUDIES)}")
    modname = STUDIES[name]
    try:
        mod = importlib.import_module(modname)
    except ModuleNotFoundError as e:
        if e.name == modname:
            raise StudyNotAvailable(
                f"the study {name!r} is not available: module {modname} does not exist yet"
            ) from None
        raise StudyNotAvailable(f"the study {name!r} cannot be imported: {e}") from e
    except ImportError as e:
        raise StudyNotAvailable(f"the study {name!r} cannot be imported: {e}") from e
    missing = [a for a in ("add_arguments", "main") if not callable(getattr(mod, a, None))]
    if missing:
        raise StudyNotAvailable(f"the study module {modname} lacks {', '.join(missing)}")
    return mod
