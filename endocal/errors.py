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



def no_file(path: object, missing: str, what: str, suffix: str) -> EndoError:
    """The error for a ``what`` file that is not at ``path``: ``missing`` where nothing is there, and for a folder
    (``run`` given for ``run/best.pt``, a session folder for its session.toml) a message that says so and names the
    files inside it that end in ``suffix``."""
    from pathlib import Path

    path = Path(str(path))
    if not path.is_dir():
        return EndoError(missing)
    inside = sorted(p.name for p in path.iterdir() if p.is_file() and p.name.endswith(suffix))
    found = f" (it holds {', '.join(inside[:3])}{', ...' if len(inside) > 3 else ''})" if inside else ""
    return EndoError(f"{path} is a folder{found}; give the {what} itself")
