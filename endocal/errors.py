"""The one exception type a user sees: its message says what is wrong and what to do."""


class EndoError(Exception):
    """A problem with the user's input or setup. The CLI prints ``str(err)`` on one line and exits non-zero."""
