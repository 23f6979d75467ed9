"""How many threads the OpenBLAS under ``numpy.linalg`` may use while a piece of code runs.

The delay margin's dense eigenvalue problems (order ~1000) run about five times
faster on one thread than on two when other processes share the cores (measured on a
loaded 2-core machine: 3.9 s against 23 s for the inventory margin), and one thread
gives the same rounding every time. numpy offers no setter, so :func:`blas_threads`
finds the OpenBLAS that numpy loaded (``/proc/self/maps``) and calls its own
``*_set_num_threads``; where there is none (another BLAS, another OS) it does nothing.
"""
from __future__ import annotations

import ctypes
import threading
from contextlib import contextmanager
from functools import lru_cache
from typing import Iterator

#: The setter/getter pairs of the OpenBLAS builds numpy ships or links (64-bit-integer builds first).
_SYMBOLS = (("scipy_openblas_set_num_threads64_", "scipy_openblas_get_num_threads64_"),
            ("scipy_openblas_set_num_threads", "scipy_openblas_get_num_threads"),
            ("openblas_set_num_threads64_", "openblas_get_num_threads64_"),
            ("openblas_set_num_threads", "openblas_get_num_threads"))


@lru_cache(maxsize=1)
def _controls() -> tuple | None:
    """(set, get) of the loaded OpenBLAS, or None."""
    import numpy.linalg  # noqa: F401 - the library must be loaded to be found
    try:
        with open("/proc/self/maps", encoding="utf-8", errors="replace") as f:
            paths = sorted({line.split()[-1] for line in f if "openblas" in line.lower() and "/" in line})
    except OSError:
        return None
    for path in paths:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for set_name, get_name in _SYMBOLS:
            if hasattr(lib, set_name) and hasattr(lib, get_name):
                setter, getter = getattr(lib, set_name), getattr(lib, get_name)
                setter.argtypes, setter.restype, getter.restype = [ctypes.c_int], None, ctypes.c_int
                return setter, getter
    return None


@contextmanager
def blas_threads(count: int) -> Iterator[None]:
    """Run the body with numpy's OpenBLAS on ``count`` threads, then restore the previous count.

    Only on the main thread: the count is the whole process's, and OpenBLAS does not promise
    that changing it is safe while another thread is inside a BLAS call (a node's background
    thread leaves it alone, and runs as fast as the cores allow).
    """
    controls = _controls() if threading.current_thread() is threading.main_thread() else None
    if controls is None:
        yield
        return
    setter, getter = controls
    before = int(getter())
    setter(int(count))
    try:
        yield
    finally:
        setter(before)
