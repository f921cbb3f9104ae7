"""Figure creation and saving for the studies (matplotlib, an optional dependency: the
``report`` extra).

Figures are built on matplotlib's object API with the Agg canvas (no pyplot, no global state, no
display needed) and written atomically as PNG. matplotlib is imported only when a figure is made.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

from . import StudyUsageError
from .report import atomic_write_bytes

__all__ = ["new_figure", "require_matplotlib", "save_figure"]


def require_matplotlib() -> None:
    """Raise :class:`StudyUsageError` (before any work) when matplotlib is missing."""
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise StudyUsageError(
            "the figures need matplotlib: pip install 'koopfast[report]' (or pass --no-figures)"
        ) from None


def new_figure(size: tuple[float, float]):
    """A matplotlib ``Figure`` of ``size`` inches with constrained layout on an Agg canvas."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=size, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save_figure(fig, path: str | os.PathLike, dpi: int = 130) -> Path:
    """Render ``fig`` to PNG in memory and write it to ``path`` atomically."""
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight")
    return atomic_write_bytes(path, buf.getvalue())
