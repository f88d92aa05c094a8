"""The one exception type a user sees: its message says what is wrong and what to do."""


class EndoError(Exception):
    """A problem with the user's input or setup. The CLI prints ``str(err)`` on one line and exits non-zero."""


class SettingError(EndoError):
    """A setting with a bad value: ``str(err)`` names it in the library's own words (``what``); a front end that
    exposes the setting under another name (the CLI's flags) rebuilds the message from ``setting``, ``value`` and
    ``problem``."""

    def __init__(self, setting: str, what: str, value: object, problem: str) -> None:
        super().__init__(f"{what} {value!r} {problem}")
        self.setting, self.what, self.value, self.problem = setting, what, value, problem

    def __reduce__(self) -> tuple[type, tuple[str, str, object, str]]:
        # pickled by its four fields, so it crosses from a worker process intact (Exception pickles ``args`` only)
        return type(self), (self.setting, self.what, self.value, self.problem)
