"""A user's plant code, run with a time budget and never allowed to end the process.

Every method of a ``type: python`` plant class (and the import of its module, and
its constructor) runs through :func:`call`: whatever it raises, ``SystemExit`` and
``KeyboardInterrupt`` included, becomes one :class:`UserCodeError` naming the
method, which the loader reports as a scenario error (exit 2) and a run as a
failed agent (exit 3); a call that has not returned within its budget is
interrupted the same way.

The budget is kept by one watchdog thread per process. A call records its thread
and deadline; when the deadline passes, the watchdog raises an exception in that
thread (``PyThreadState_SetAsyncExc``), which pure-Python code, an endless loop
included, receives at its next bytecode boundary, in whichever thread it runs (an
agent steps on its executor's thread, so ``signal.setitimer``, main-thread only,
would not do). Code that cannot be interrupted that way (a C extension that never
returns, or a loop that swallows the exception) is given one more budget, then the
watchdog prints one line and ends the process with exit 2 while a scenario is being
validated, 3 otherwise: never a hang. A subprocess probe at check time would catch
C-level hangs too, but not the calls of a run, and would run the user's module twice.
"""
from __future__ import annotations

import contextlib
import ctypes
import inspect
import os
import signal
import sys
import threading
import time
from typing import Any, Callable

from .errors import ModelError, Stopped

#: Seconds any one call of a user's plant code may take, unless its scenario says otherwise.
DEFAULT_BUDGET_S = 5.0
#: The longest budget a scenario may give.
MAX_BUDGET_S = 3600.0
#: What is guarded of a user's class: its methods and its properties.
GUARDED_METHODS = ("dynamics", "output", "steady_state", "steady_input", "storage", "storage_gradient", "describe")
GUARDED_PROPERTIES = ("lipschitz", "n_states")


class UserCodeError(ModelError):
    """A user's plant code raised (anything) or overran its budget; ``method`` names what was called."""

    def __init__(self, method: str, what: str, who: str = "a python plant") -> None:
        super().__init__("", f"{method} {what}")
        self.method, self.what, self.who = method, what, who


class _Overrun(BaseException):
    """Raised by the watchdog in a thread whose user code overran its budget (not an Exception)."""


class _Call:
    __slots__ = ("deadline", "budget", "method", "label", "fired")

    def __init__(self, deadline: float, budget: float, method: str, label: str) -> None:
        self.deadline, self.budget, self.method, self.label, self.fired = deadline, budget, method, label, False


_lock = threading.Lock()
_active: dict[int, _Call] = {}
_watchdog: threading.Thread | None = None
_validating = 0
_last_sigint = -1.0
_own_sigint = False


def _describe(exc: BaseException) -> str:
    text = " ".join(str(exc).split())
    return type(exc).__name__ + (f": {text}" if text else "")


def _set_async(ident: int, exc: type[BaseException] | None) -> None:
    ctypes.pythonapi.PyThreadState_SetAsyncExc(ctypes.c_ulong(ident), ctypes.py_object(exc) if exc else None)


def _watch() -> None:
    while True:
        time.sleep(0.05)
        now = time.monotonic()
        with _lock:
            calls = list(_active.items())
            for ident, c in calls:
                if not c.fired and now > c.deadline:
                    c.fired = True
                    c.deadline = now + max(c.budget, 1.0)     # the grace before the last resort
                    _set_async(ident, _Overrun)
                elif c.fired and now > c.deadline:
                    code = 2 if _validating else 3
                    print(f"error: {c.label}: {c.method} did not return within {c.budget:g} s and could not be "
                          f"interrupted (exit {code})", file=sys.stderr, flush=True)
                    os._exit(code)


def _on_sigint(signum, frame) -> None:
    global _last_sigint
    _last_sigint = time.monotonic()
    signal.default_int_handler(signum, frame)


def _start() -> None:
    """Start the watchdog (once) and, in the main thread, tell a real Ctrl-C from user code's."""
    global _watchdog, _own_sigint
    if _watchdog is None:
        _watchdog = threading.Thread(target=_watch, name="passcoord-user-code-watchdog", daemon=True)
        _watchdog.start()
    if not _own_sigint and threading.current_thread() is threading.main_thread():
        with contextlib.suppress(ValueError, TypeError):
            if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
                signal.signal(signal.SIGINT, _on_sigint)
                _own_sigint = True


def _real_interrupt(since: float) -> bool:
    """Whether a KeyboardInterrupt is a Ctrl-C (rather than raised by the user's code)."""
    if threading.current_thread() is not threading.main_thread():
        return False                       # signals interrupt the main thread only
    if _own_sigint:
        return _last_sigint >= since
    # SIGINT ignored (a job started in the background inherits that) or not handled in Python:
    # no Ctrl-C can raise KeyboardInterrupt, so the user's code did
    return signal.getsignal(signal.SIGINT) not in (signal.SIG_IGN, signal.SIG_DFL, None)


def call(method: str, budget: float, fn: Callable, *args: Any, label: str = "a python plant", **kwargs: Any):
    """``fn(*args, **kwargs)`` as user code: any exception or an overrun is a :class:`UserCodeError`.

    Parameters
    ----------
    method : str
        What is called, as the error names it (``"steady_state()"``).
    budget : float
        Seconds the call may take.
    fn : callable
        The user's code.
    label : str
        Who the code belongs to, for the last-resort line (``"agent 2's plant"``).
    """
    ident = threading.get_ident()
    if ident in _active:                   # a guarded call inside a guarded call: the outer one keeps time
        return fn(*args, **kwargs)
    _start()
    start = time.monotonic()
    entry = _Call(start + budget, budget, method, label)
    try:
        try:
            with _lock:
                _active[ident] = entry
            result = fn(*args, **kwargs)
        finally:
            with _lock:
                _active.pop(ident, None)
                if entry.fired:
                    _set_async(ident, None)   # an exception the watchdog raised too late for fn is dropped
        if entry.fired:
            raise _Overrun
        return result
    except _Overrun:
        _active.pop(ident, None)
        raise UserCodeError(method, f"did not return within {budget:g} s (an endless loop?)", label) from None
    except UserCodeError:
        raise
    except KeyboardInterrupt:
        if _real_interrupt(start):
            raise
        raise UserCodeError(method, "raised KeyboardInterrupt", label) from None
    except Stopped:
        if Stopped.last_signal >= start and threading.current_thread() is threading.main_thread():
            raise                              # SIGTERM arrived while the user's code ran: a stop
        raise UserCodeError(method, "raised Stopped", label) from None
    except BaseException as exc:  # noqa: BLE001 - SystemExit, GeneratorExit, anything: the user's, named
        raise UserCodeError(method, f"raised {_describe(exc)}", label) from None


@contextlib.contextmanager
def validating():
    """While a scenario is validated, the watchdog's last resort exits 2 (invalid input), else 3."""
    global _validating
    _validating += 1
    try:
        yield
    finally:
        _validating -= 1


def _guard_method(name: str, fn: Callable) -> Callable:
    def guarded(self, *args, **kwargs):
        return call(f"{name}()", self._passcoord_budget, fn, self, *args, label=self._passcoord_label, **kwargs)
    guarded.__name__, guarded.__qualname__, guarded.__doc__ = fn.__name__, fn.__qualname__, fn.__doc__
    return guarded


def _guard_property(name: str, prop: property) -> property:
    def get(self):
        return call(name, self._passcoord_budget, prop.fget, self, label=self._passcoord_label)
    return property(get, doc=prop.__doc__)


_classes: dict[tuple[type, float], type] = {}


def guarded_class(cls: type, budget: float, base: type) -> type:
    """A subclass of the user's ``cls`` whose methods (those not inherited from ``base``) run through :func:`call`.

    The subclass keeps the user's name and module, so ``isinstance`` and the class's
    attributes behave as written; only ``type(plant) is cls`` differs.
    """
    key = (cls, budget)
    if key not in _classes:
        ns: dict[str, Any] = {"__module__": cls.__module__, "__qualname__": cls.__qualname__,
                              "__doc__": cls.__doc__, "_passcoord_budget": budget,
                              "_passcoord_label": "a python plant"}
        for name in GUARDED_METHODS + GUARDED_PROPERTIES:
            owner = next((k for k in cls.__mro__ if name in vars(k)), None)
            if owner is None or owner is base or owner in base.__mro__:
                continue                   # the package's own code
            attr = inspect.getattr_static(cls, name)
            if isinstance(attr, property) and attr.fget is not None:
                ns[name] = _guard_property(name, attr)
            elif inspect.isfunction(attr):
                ns[name] = _guard_method(name, attr)
        _classes[key] = type(cls)(cls.__name__, (cls,), ns)
    return _classes[key]
