"""The errors a user can act on. Each message names the setting or the file and what to do;
the command lines print it as one line (no traceback) and exit with a non-zero code."""


class SafeTorchRLError(Exception):
    """Base of the errors whose message is the whole story."""


class TrainingDiverged(SafeTorchRLError, RuntimeError):
    """Most of a run's gradient steps were skipped for non-finite losses."""


class Terminated(BaseException):
    """The process was asked to stop (SIGTERM: ``kill``, ``timeout``, a cluster's scheduler). A
    ``BaseException``, as ``KeyboardInterrupt`` is: the run records itself as failed, writes what it
    has and releases its directory on the way out; nothing should catch it as an error to go on from.
    ``received`` holds the signal's name once one came: raised inside library code, the exception
    can come out as another one (tensordict's ``__bool__`` turns it into a RuntimeError)."""

    received: str | None = None

    @classmethod
    def from_received(cls) -> "Terminated":
        """The exception for the signal that came (:attr:`received`)."""
        return cls(f"terminated by signal {cls.received}")


class RunOutputError(SafeTorchRLError, OSError):
    """A run's results could not be written (a full disk, a read-only directory); the message
    says where they can be read instead."""
