"""Errors a user can fix. The command line prints them as one line and exits 2."""

import signal


class UserError(Exception):
    """Bad input from the user: an option value, a missing or malformed file.

    The message must name what is wrong (file, field or flag) and what was expected.
    """


def process_exit(code: int | None) -> str:
    """How a child process ended, for a message: 'exit code 1', 'killed by SIGKILL, e.g. out of memory' (the
    kernel's out-of-memory killer sends SIGKILL), 'killed by signal 77'; None: 'still running'."""
    if code is None:
        return "still running"
    if code >= 0:
        return f"exit code {code}"
    if -code in {int(sig) for sig in signal.Signals}:
        name = signal.Signals(-code).name
        return f"killed by {name}, e.g. out of memory" if -code == signal.SIGKILL else f"killed by {name}"
    return f"killed by signal {-code}"
