"""User-facing errors: each prints as one line that names where the problem is and what to do.

The CLI catches :class:`ChorusError` and prints ``error: <message>`` with a non-zero exit; anything
else is a bug and keeps its traceback.
"""

from __future__ import annotations

from pathlib import Path


class ChorusError(Exception):
    """A mistake in user input (files, flags, configs) rather than a bug in CHORUS."""


class DataError(ChorusError):
    """Bad data on disk or in memory, located by file and field.

    >>> str(DataError("meta/info.json", "fps", "is 15 but the manifest says 30"))
    'meta/info.json: fps: is 15 but the manifest says 30'
    """

    def __init__(self, path: str | Path | None, field: str | None, message: str) -> None:
        self.path = None if path is None else str(path)
        self.field = field
        self.message = message
        parts = [p for p in (self.path, field, message) if p]
        super().__init__(": ".join(parts))


class EmbodimentError(ChorusError):
    """An embodiment spec that is unknown or inconsistent."""


def require_new_dir(path: str | Path) -> Path:
    """An output directory that must not hold anything yet (nothing is ever overwritten silently)."""
    path = Path(path)
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise ChorusError(f"{path}: directory exists and is not empty")
    return path


def did_you_mean(name: str, choices: list[str] | tuple[str, ...]) -> str:
    """A ' (did you mean 'x'?)' suffix for the closest choice, or '' when nothing is close."""
    import difflib

    close = difflib.get_close_matches(name, list(choices), n=1, cutoff=0.5)
    return f" (did you mean '{close[0]}'?)" if close else ""
