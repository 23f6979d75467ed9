"""Small validators shared by the model constructors.

Each raises :class:`ModelError` naming the field, so a scenario error can point
at the exact entry of the file.
"""
from __future__ import annotations

import math
import re
from typing import Any, Iterable, Mapping

from .errors import ModelError

_NUMERIC_TEXT = re.compile(r"^[-+]?(\d[\d_]*\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def number(spec: Mapping[str, Any], key: str, default: float | None = None, *,
           positive: bool = False, nonnegative: bool = False) -> float:
    """``spec[key]`` as a finite float (bool and text refused)."""
    if key not in spec or spec[key] is None:
        if default is None:
            raise ModelError(key, "missing (a number)")
        return float(default)
    return check_number(spec[key], key, positive=positive, nonnegative=nonnegative)


def check_number(value: Any, field: str, *, positive: bool = False,
                 nonnegative: bool = False) -> float:
    """A finite number (not a bool) with the asked sign, else a :class:`ModelError` naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        hint = ""
        if isinstance(value, str) and _NUMERIC_TEXT.match(value.strip()):
            hint = (" (YAML reads it as text: write a number, unquoted, with a decimal point and a signed"
                    " exponent, e.g. 1.0e-3 or 1.0e+3)")
        raise ModelError(field, f"must be a number (got {value!r}){hint}")
    try:
        value = float(value)
    except OverflowError:
        raise ModelError(field, "must be finite (got an integer too large for a float)") from None
    if not math.isfinite(value):
        raise ModelError(field, f"must be finite (got {value})")
    if positive and value <= 0:
        raise ModelError(field, f"must be > 0 (got {value:g})")
    if nonnegative and value < 0:
        raise ModelError(field, f"must be >= 0 (got {value:g})")
    return value


def number_list(value: Any, field: str, length: int | None = None) -> list[float]:
    """A list of numbers (of ``length`` when given), else a :class:`ModelError`."""
    if not isinstance(value, list):
        raise ModelError(field, f"must be a list of numbers (got {value!r})")
    if length is not None and len(value) != length:
        raise ModelError(field, f"must have {length} entries (got {len(value)})")
    return [check_number(v, f"{field}[{n}]") for n, v in enumerate(value)]


def no_unknown(spec: Mapping[str, Any], allowed: Iterable[str]) -> None:
    """Refuse a key of ``spec`` not in ``allowed``, naming it and the known ones."""
    allowed = list(allowed)
    for key in spec:
        if key not in allowed:
            name = str(key)
            raise ModelError(name if name.isprintable() else repr(name),
                             f"unknown field (expected one of: {', '.join(allowed)})")


def mapping(value: Any, field: str) -> Mapping[str, Any]:
    """``value`` if it is a mapping, else a :class:`ModelError` naming ``field``."""
    if not isinstance(value, dict):
        raise ModelError(field, f"must be a mapping (got {type(value).__name__}: {value!r})")
    return value
