"""One writer for every file a run leaves: atomic, and any failure is a failed save.

A full disk or a file-size limit does not always surface as an ``OSError``: ``torch.save``
raises ``RuntimeError`` ("unexpected pos ..."), matplotlib may raise anything its backend
does. :func:`atomic_write` writes a temporary file beside the target, flushes it to disk and
renames it over the target, so a reader sees the old file or the new one, never part of one;
whatever the write raises, the temporary file is removed and :class:`SaveError` (an
``OSError``, so the callers' save handlers catch it) names the file and the cause.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import IO, Callable


class SaveError(OSError):
    """A file of the run could not be written; the previous version (if any) is unchanged."""


def atomic_write(path: str | os.PathLike, write: Callable[[IO], object], *, binary: bool = True) -> Path:
    """Write ``path`` by ``write(file)``, atomically (module doc). Returns the path."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except Exception as error:  # noqa: BLE001 - every failure of a save is the same failure
        tmp.unlink(missing_ok=True)
        if isinstance(error, SaveError):
            raise
        raise SaveError(f"writing {path} failed ({type(error).__name__}: {error})") from error
    except BaseException:  # an interrupt: no partial file either, and the interrupt goes on
        tmp.unlink(missing_ok=True)
        raise
    return path
