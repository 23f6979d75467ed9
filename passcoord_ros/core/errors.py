"""Named exceptions of the numerical core.

A :class:`ModelError` carries the path of the offending field relative to the
object that raised it (``"a"``, ``"terms[1].frequency"``); the scenario loader
prefixes the path of that object in the file and turns it into a
:class:`ScenarioError`, whose text is the one line a user sees.
"""
from __future__ import annotations


class PasscoordError(Exception):
    """Base class of every error this package raises on purpose."""


class ModelError(PasscoordError, ValueError):
    """A model parameter is invalid; ``field`` names it, ``message`` says why."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}" if field else message)
        self.field = field
        self.message = message

    def under(self, prefix: str) -> "ModelError":
        """The same error with ``prefix`` prepended to the field path."""
        if not prefix:
            return self
        if not self.field:
            return ModelError(prefix, self.message)
        sep = "" if self.field.startswith("[") else "."
        return ModelError(f"{prefix}{sep}{self.field}", self.message)


class UsageError(PasscoordError):
    """A bad command line or parameter; its text is the one line shown."""


class ScenarioError(PasscoordError):
    """A scenario file is invalid. ``str()`` is the one-line user message."""

    def __init__(self, file: str, field: str, message: str) -> None:
        self.file = file
        self.field = field
        self.message = message
        where = f"{file}: {field}" if field else file
        super().__init__(f"{where}: {message}")
