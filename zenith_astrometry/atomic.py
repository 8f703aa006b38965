"""Atomic file output: write to a temporary file in the target's folder, then ``os.replace``.

A reader (or a crash) never sees a half-written file; on any error the temporary file is
removed and the target is left as it was. Used for every output the package writes.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import tempfile

__all__ = ["atomic_path", "json_text", "jsonable", "savefig", "write_bytes", "write_json",
           "write_table", "write_text"]


@contextlib.contextmanager
def atomic_path(path, suffix: str = ".tmp", mode: int = 0o644, fsync: bool = False):
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    The folder is created if needed. ``mode`` is the permission of the final file (mkstemp
    makes 0600 files); ``fsync`` flushes the data to disk before the rename.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{os.path.basename(path)}.", suffix=suffix,
                               dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, mode)
        if fsync:
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def write_bytes(path, data: bytes, fsync: bool = False) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path, fsync=fsync) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def write_text(path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)


def savefig(fig, path, dpi: int = 110, close: bool = True) -> None:
    """Save a matplotlib figure as PNG atomically (and close it)."""
    try:
        with atomic_path(path, suffix=".png") as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    finally:
        if close:
            import matplotlib.pyplot as plt

            plt.close(fig)


def jsonable(obj):
    """``obj`` with numpy scalars/arrays turned into Python values and non-finite floats
    into None, so that it serialises as strict JSON (RFC 8259: no NaN, no Infinity)."""
    import numpy as np

    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return float(obj) if math.isfinite(obj) else None
    return obj


def json_text(doc, indent: int | None = 1) -> str:
    """One strict JSON document (see :func:`jsonable`), newline-terminated."""
    return json.dumps(jsonable(doc), allow_nan=False, indent=indent) + "\n"


def write_json(path, doc, indent: int | None = 1) -> None:
    """Write ``doc`` as strict JSON to ``path`` atomically."""
    write_text(path, json_text(doc, indent=indent))


def write_table(table, path, format: str) -> None:
    """Write an astropy Table to ``path`` atomically in ``format`` (e.g. ``"ascii.ecsv"``)."""
    ext = os.path.splitext(os.fspath(path))[1] or ".tmp"
    with atomic_path(path, suffix=ext) as tmp:
        table.write(tmp, format=format, overwrite=True)
