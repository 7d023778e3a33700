"""Claiming a run directory: one process writes a run at a time, and a run is never written over.

Two runs started in the same second with the same experiment, safety and seed (say
``algo=maddpg`` and ``algo=iddpg``) used to get one directory: both exited 0 and one's results
were lost. Three mechanisms keep that from happening:

- :func:`unique_run_dir`: the command line's default run directory is created atomically
  (``os.mkdir``) before Hydra writes into it; a name that is taken gets ``_2``, ``_3``...
- :class:`RunClaim`: ``train()`` holds ``run.lock`` (pid, host, time; created with
  ``O_EXCL``) while it writes, so a second process, a resume included, is refused while the
  first is alive; a lock left by a process that died on this host is taken over, with a warning,
  with the temporary files its atomic writes left. The command line takes the claim before Hydra
  writes its record and log into a named or resumed directory; ``train()`` in the same process
  then holds it on (the claim is re-entrant within a process).
- a directory that already holds a run (``metrics.json`` or ``checkpoint.pt``) is refused
  unless the command resumes it.
"""
from __future__ import annotations

import logging
import os
import socket
import time
from pathlib import Path

from safe_torchrl.errors import SafeTorchRLError

log = logging.getLogger(__name__)

LOCK = "run.lock"
RUN_FILES = ("metrics.json", "checkpoint.pt")  # what a run leaves first: their presence means "a run is here"


class RunDirError(SafeTorchRLError, ValueError):
    """A run directory that another run owns, or holds, or that cannot be claimed."""


def held_run(run_dir: Path) -> str | None:
    """The first of :data:`RUN_FILES` that ``run_dir`` holds, else None."""
    return next((name for name in RUN_FILES if (run_dir / name).exists()), None)


def unique_run_dir(path: str | os.PathLike, attempts: int = 1000) -> Path:
    """Create ``path`` (or ``path_2``, ``path_3``... when it exists) atomically and return it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for n in range(1, attempts + 1):
        candidate = path if n == 1 else path.with_name(f"{path.name}_{n}")
        try:
            candidate.mkdir()
            return candidate
        except FileExistsError:
            continue
    raise RunDirError(f"{path} and {attempts - 1} numbered variants exist; set hydra.run.dir to a new directory")


def remove_stale_temporaries(run_dir: Path) -> None:
    """Delete the temporary files (``.<name>.tmp-<pid>``, :func:`~safe_torchrl.atomic.atomic_write`)
    that a process killed mid-write left in ``run_dir``: their pid is dead on this host."""
    for tmp in run_dir.glob(".*.tmp-*"):
        pid = tmp.name.rpartition("-")[2]
        if pid.isdigit() and int(pid) != os.getpid() and not _pid_alive(int(pid)):
            tmp.unlink(missing_ok=True)


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, another user's
        return True
    return True


class RunClaim:
    """``run_dir/run.lock`` held by this process until :meth:`release` (module doc)."""

    def __init__(self, run_dir: str | os.PathLike, *, resume: bool):
        self.path = Path(run_dir) / LOCK
        self.owner = f"pid {os.getpid()} on {socket.gethostname()} since {time.strftime('%Y-%m-%d %H:%M:%S')}"
        run_dir = Path(run_dir)
        if not resume and (found := held_run(run_dir)):
            raise RunDirError(f"{run_dir} already holds a run ({found}); choose another directory (hydra.run.dir), "
                              f"or continue that run with resume={run_dir}")
        self._take()

    def _take(self) -> None:
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                holder = self._holder()
                if holder == "this process":  # the command line's claim: held on by this train()
                    self.path.write_text(self.owner + "\n")
                    return
                if holder is None:  # stale: its process is gone; take it over
                    log.warning("%s was left by a run that is no longer alive; taking the directory over",
                                self.path)
                    self.path.unlink(missing_ok=True)
                    remove_stale_temporaries(self.path.parent)
                    continue
                raise RunDirError(f"{self.path.parent} is being written by {holder}; wait for that run to end or "
                                  f"choose another directory (if that process is gone, delete {self.path})") from None
            with os.fdopen(fd, "w") as f:
                f.write(self.owner + "\n")
            return
        raise RunDirError(f"{self.path} could not be taken; another process claims the directory at the same time")

    def _holder(self) -> str | None:
        """Who holds the lock, or None when that process is dead (on this host) or the file is unreadable."""
        try:
            text = self.path.read_text().strip()
        except OSError:
            return "another process"
        parts = text.split()
        if len(parts) >= 4 and parts[0] == "pid" and parts[1].isdigit():
            if parts[3] == socket.gethostname() and int(parts[1]) == os.getpid():
                return "this process"
            if parts[3] == socket.gethostname() and not _pid_alive(int(parts[1])):
                return None
            return text
        if not text:  # a claim being written now, or a crash before the write (then it is old)
            return None if time.time() - self.path.stat().st_mtime > 5 else "another process (claiming it now)"
        return text

    def release(self) -> None:
        """Remove the lock, if it is still this process's."""
        try:
            if self.path.read_text().strip() == self.owner:
                self.path.unlink()
        except OSError:
            pass
