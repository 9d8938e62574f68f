"""Exit statuses and the user-error type shared by the command lines."""

from __future__ import annotations

import signal

EXIT_USAGE = 2
EXIT_NAN = 3


class UsageError(ValueError):
    """A mistake in what the user asked for; reported as one line."""


EXIT_STOPPED = 128 + signal.SIGTERM
"""Status of a sweep that SIGTERM stopped at a chunk boundary (what a shell reports for a
process SIGTERM ended)."""
