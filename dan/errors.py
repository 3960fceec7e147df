"""User-facing errors. Imports nothing from dan."""


class DanError(Exception):
    """A failure the user can fix: bad input, missing system library, damaged data.

    The CLI prints it as one line, ``danctl: error: <message>``, and exits with code 2.
    Anything else that escapes is a bug and keeps its traceback.
    """
