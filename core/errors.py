"""Errors a user can fix. The command line prints them as one line and exits 2."""


class UserError(Exception):
    """Bad input from the user: an option value, a missing or malformed file.

    The message must name what is wrong (file, field or flag) and what was expected.
    """
