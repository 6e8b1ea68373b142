"""Command lines whose reader closes the output early (``companion command status | head -1``)."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable

#: the exit status of a command whose reader closed its output early: 128 + SIGPIPE, what a
#: shell reports for a program the signal ended
BROKEN_PIPE_STATUS = 141


def quiet_when_closed(run: Callable[[], int]) -> int:
    """``run()``'s exit status, its output flushed; if the reader of standard output has closed
    it (``BrokenPipeError``), nothing more is written (the rest, and the interpreter's flush at
    exit, go to ``/dev/null``), no traceback, and the status is :data:`BROKEN_PIPE_STATUS`."""
    try:
        status = run()
        sys.stdout.flush()  # a closed pipe is found here, not at the interpreter's exit
        return status
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
        return BROKEN_PIPE_STATUS
