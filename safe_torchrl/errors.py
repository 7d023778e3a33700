"""The errors a user can act on. Each message names the setting or the file and what to do;
the command lines print it as one line (no traceback) and exit with a non-zero code."""


class SafeTorchRLError(Exception):
    """Base of the errors whose message is the whole story."""


class RunOutputError(SafeTorchRLError, OSError):
    """A run's results could not be written (a full disk, a read-only directory); the message
    says where they can be read instead."""
