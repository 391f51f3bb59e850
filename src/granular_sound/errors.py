"""Errors that the command line turns into one-line messages with exit status 2."""


class InputError(ValueError):
    """A user-supplied value, file or option that cannot be accepted.

    The message names the offending value and what would be accepted; the CLI prints
    it on one line (no traceback) and exits with status 2, before any work starts.
    """
