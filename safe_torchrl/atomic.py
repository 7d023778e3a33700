"""One writer for every file a run leaves: atomic, and any failure is a failed save.

A full disk or a file-size limit does not always surface as an ``OSError``: ``torch.save``
raises ``RuntimeError`` ("unexpected pos ..."), matplotlib may raise anything its backend
does. :func:`atomic_write` writes a temporary file beside the target, flushes it to disk and
renames it over the target, so a reader sees the old file or the new one, never part of one;
whatever the write raises, the temporary file is removed and :class:`SaveError` (an
``OSError``, so the callers' save handlers catch it) names the file and the cause.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import IO, Callable


class SaveError(OSError):
    """A file of the run could not be written; the previous version (if any) is unchanged."""


def atomic_write(path: str | os.PathLike, write: Callable[[IO], object], *, binary: bool = True) -> Path:
    """Write ``path`` by ``write(file)``, atomically (module doc), creating its directory if
    missing. Returns the path."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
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


def check_writable(path: str | os.PathLike, *, directory: bool = False) -> None:
    """Before the work: refuse (:class:`SaveError`) an output that could not be written, a file
    whose directory is missing or read-only, or a directory (``directory=True``) that cannot be
    created or written, so that no finished computation is thrown away at its last step."""
    path = Path(path)
    folder = path if directory else path.parent
    existing = next((p for p in (folder, *folder.parents) if p.exists()), None)
    if directory and path.exists() and not path.is_dir():
        raise SaveError(f"{path} is a file, not a directory; choose a directory for the output")
    if not directory and path.is_dir():
        raise SaveError(f"{path} is a directory; give a file name for the output")
    if existing is None or not existing.is_dir() or not os.access(existing, os.W_OK | os.X_OK):
        raise SaveError(f"{path} cannot be written ({existing or folder} is not a writable directory); choose "
                        "another output path")


def file_sha256(path: str | os.PathLike) -> str:
    """The SHA-256 of a file's bytes (hex): what a run records of its weights, so that a file
    copied in from another run is told apart."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()
