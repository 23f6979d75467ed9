"""Named exceptions of the numerical core, and the exit status each ends ``passcoord`` with.

A :class:`ModelError` carries the path of the offending field relative to the
object that raised it (``"a"``, ``"terms[1].frequency"``); the scenario loader
prefixes the path of that object in the file and turns it into a
:class:`ScenarioError`, whose text is the one line a user sees.
"""
from __future__ import annotations

import time

#: ``passcoord``'s exit status (and a launched run's): 0 done and converged, 1 done and not converged,
#: 2 invalid input, 3 the run failed (or was interrupted).
EXIT_OK, EXIT_NOT_CONVERGED, EXIT_INVALID, EXIT_FAILED = 0, 1, 2, 3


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


class Stopped(BaseException):
    """SIGTERM: stop as Ctrl-C does (records kept, exit 3), without a traceback.

    A ``BaseException``, as ``KeyboardInterrupt`` is: the signal can arrive while a user's
    plant or cost runs, and the ``except Exception`` that names a failing model must not
    take the stop for the model's failure.
    """

    #: ``time.monotonic()`` of the last SIGTERM (:func:`stop_by_signal`): user code that raises
    #: a Stopped of its own, with no signal since it was called, is the user's error.
    last_signal = float("-inf")


def stop_by_signal() -> None:
    """Handle SIGTERM: note when, then raise :class:`Stopped` wherever the main thread is."""
    Stopped.last_signal = time.monotonic()
    raise Stopped()
