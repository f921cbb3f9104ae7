"""Report helpers shared by the studies: atomic file writes, JSON, CSV, Markdown and text
tables, the output folder check, a progress bar. (Figures: :mod:`koopfast.studies.figures`.)

Every writer here goes through :func:`atomic_write_bytes`: the content is written to a temporary
file in the target's folder, flushed to disk and renamed over the target, so an interrupted run
never leaves a half-written file under the final name (the previous version, if any, survives).
Nothing here imports matplotlib or any other optional dependency.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

import numpy as np

__all__ = [
    "Progress",
    "atomic_write_bytes",
    "atomic_write_json",
    "atomic_write_text",
    "ensure_writable_dir",
    "format_value",
    "markdown_table",
    "text_table",
    "to_jsonable",
    "write_csv",
]


# -- atomic writes ---------------------------------------------------------------------------------
def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically (temporary file in the same folder, then rename).

    Parameters
    ----------
    path : path-like
        Target file; its folder must exist.
    data : bytes
        The whole content.

    Returns
    -------
    Path
        The target path.
    """
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600; give the usual permissions
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    return path


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write the string ``text`` (UTF-8) to ``path`` atomically; see :func:`atomic_write_bytes`."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def to_jsonable(obj: Any) -> Any:
    """``obj`` with numpy scalars and arrays turned into Python numbers and lists, tuples into
    lists, paths into strings, and non-finite floats into ``None`` (strict JSON has no NaN)."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    return obj


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int = 2) -> Path:
    """Serialize ``obj`` (after :func:`to_jsonable`) as strict JSON and write it atomically.

    The serialization happens before the file is touched, so an unserializable ``obj`` leaves the
    previous file intact.
    """
    text = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False) + "\n"
    return atomic_write_text(path, text)


def format_value(v: Any, floatfmt: str = "{:.3g}") -> str:
    """One table cell: floats through ``floatfmt``, ``None``/NaN as an empty string."""
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "" if not math.isfinite(float(v)) else floatfmt.format(float(v))
    return str(v)


def _columns(rows: Sequence[Mapping], columns) -> list[tuple[str, str]]:
    if columns is None:
        keys: dict[str, None] = {}
        for r in rows:
            keys.update(dict.fromkeys(r))
        columns = list(keys)
    return [(c, c) if isinstance(c, str) else (str(c[0]), str(c[1])) for c in columns]


def write_csv(
    path: str | os.PathLike, rows: Sequence[Mapping], columns: Sequence[str] | None = None
) -> Path:
    """Write ``rows`` (a list of dicts, one per line) as CSV, atomically.

    Parameters
    ----------
    path : path-like
        Target file.
    rows : list of dict
        Missing keys give empty cells; ``None`` and non-finite floats are written empty; floats
        keep full precision (``repr``).
    columns : list of str, optional
        Column order; default: every key in order of first appearance.
    """
    cols = [c for c, _ in _columns(rows, columns)]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([format_value(r.get(c), "{!r}") for c in cols])
    return atomic_write_text(path, buf.getvalue())


def markdown_table(rows: Sequence[Mapping], columns=None, floatfmt: str = "{:.3g}") -> str:
    """A GitHub-flavoured Markdown table.

    Parameters
    ----------
    rows : list of dict
        One dict per table row.
    columns : list of str or of (key, header), optional
        Which keys to show, in order, and their headers (default: every key, as its own header).
    floatfmt : str
        Format of float cells.

    Returns
    -------
    str
        The table, one line per row, ending in a newline.
    """
    cols = _columns(rows, columns)

    def esc(s: str) -> str:
        return s.replace("|", "\\|").replace("\n", " ")

    lines = ["| " + " | ".join(esc(h) for _, h in cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        lines.append(
            "| " + " | ".join(esc(format_value(r.get(k), floatfmt)) for k, _ in cols) + " |"
        )
    return "\n".join(lines) + "\n"


def text_table(rows: Sequence[Mapping], columns=None, floatfmt: str = "{:.3g}") -> str:
    """A plain-text table with aligned columns (for terminals); same arguments as
    :func:`markdown_table`. Numbers are right-aligned, text left-aligned."""
    cols = _columns(rows, columns)
    cells = [[format_value(r.get(k), floatfmt) for k, _ in cols] for r in rows]
    heads = [h for _, h in cols]
    widths = [max([len(h)] + [len(row[i]) for row in cells]) for i, h in enumerate(heads)]
    numeric = [
        all(isinstance(r.get(k), (int, float, np.number)) or r.get(k) is None for r in rows)
        for k, _ in cols
    ]

    def fmt(vals: list[str]) -> str:
        return "  ".join(
            v.rjust(w) if num else v.ljust(w)
            for v, w, num in zip(vals, widths, numeric, strict=True)
        )

    lines = [fmt(heads), "  ".join("-" * w for w in widths)] + [fmt(c) for c in cells]
    return "\n".join(line.rstrip() for line in lines) + "\n"


def ensure_writable_dir(path: str | os.PathLike) -> Path:
    """Create the folder ``path`` (and its parents) if needed and check that files can be written
    in it; raises ``OSError`` with a clear message otherwise."""
    p = Path(path)
    try:
        p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OSError(f"cannot create the output folder {str(p)!r}: {e.strerror or e}") from None
    if not p.is_dir():
        raise OSError(f"the output path {str(p)!r} is not a folder")
    try:
        fd, tmp = tempfile.mkstemp(prefix=".write-test.", dir=p)
        os.close(fd)
        os.unlink(tmp)
    except OSError as e:
        raise OSError(f"the output folder {str(p)!r} is not writable: {e.strerror or e}") from None
    return p


# -- progress bar ----------------------------------------------------------------------------------
class Progress:
    """A dependency-free text progress bar on stderr.

    On a terminal it redraws one line; otherwise (logs, CI) it prints a line at most every 10 %.

    Parameters
    ----------
    total : int
        Number of units of work.
    desc : str
        Label in front of the bar.
    stream : file, default sys.stderr
    width : int
        Characters of the bar itself.
    disable : bool
        Print nothing.

    Examples
    --------
    >>> with Progress(3, "trials", disable=True) as bar:
    ...     for _ in range(3):
    ...         bar.update()
    """

    def __init__(
        self,
        total: int,
        desc: str = "",
        stream: TextIO | None = None,
        width: int = 28,
        disable: bool = False,
    ):
        self.total = max(int(total), 0)
        self.desc = desc
        self.stream = sys.stderr if stream is None else stream
        self.width = int(width)
        self.disable = disable
        self.n = 0
        self._start = time.monotonic()
        self._last_decile = -1
        self._closed = False
        isatty = getattr(self.stream, "isatty", None)
        self._tty = bool(isatty and isatty())

    def __enter__(self) -> Progress:
        self._start = time.monotonic()
        self._draw(force=True)
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close(interrupted=exc_type is not None)

    def update(self, n: int = 1) -> None:
        """Count ``n`` more units as done."""
        self.n = min(self.n + int(n), self.total) if self.total else self.n + int(n)
        self._draw()

    def _line(self) -> str:
        elapsed = time.monotonic() - self._start
        frac = self.n / self.total if self.total else 1.0
        filled = int(round(frac * self.width))
        bar = "#" * filled + "." * (self.width - filled)
        eta = ""
        if 0 < self.n < self.total:
            eta = f" eta {elapsed / self.n * (self.total - self.n):5.1f}s"
        head = f"{self.desc}: " if self.desc else ""
        return f"{head}[{bar}] {self.n}/{self.total} {100 * frac:3.0f}% {elapsed:6.1f}s{eta}"

    def _draw(self, force: bool = False) -> None:
        if self.disable or self._closed:
            return
        if self._tty:
            self.stream.write("\r" + self._line() + "\x1b[K")
            self.stream.flush()
            return
        decile = int(10 * self.n / self.total) if self.total else 10
        if force or decile > self._last_decile or self.n == self.total:
            self._last_decile = decile
            self.stream.write(self._line() + "\n")
            self.stream.flush()

    def close(self, interrupted: bool = False) -> None:
        """Finish the bar (a newline on a terminal)."""
        if self.disable or self._closed:
            self._closed = True
            return
        if self._tty:
            self.stream.write(
                "\r" + self._line() + ("  interrupted" if interrupted else "") + "\x1b[K\n"
            )
        elif interrupted:
            self.stream.write(self._line() + "  interrupted\n")
        self.stream.flush()
        self._closed = True
