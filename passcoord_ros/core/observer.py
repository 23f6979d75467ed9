"""The local disturbance observer eta' = (S - L D) eta + L d (Lemma 1).

For k known frequencies the observer has dimension 2k + 1: one state for the
constant d_i^0 and a harmonic pair per frequency. De picks the sinusoid part,
so De eta estimates the disturbance and d - De eta estimates d_i^0. With no
frequency the observer is a first-order filter of d whose state estimates d_i^0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import ModelError


def observer_matrices(frequencies: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(S, D, De) of the exosystem that generates d_i(t)."""
    k = len(frequencies)
    s = np.zeros((2 * k + 1, 2 * k + 1))
    for n, w in enumerate(frequencies):
        a = 1 + 2 * n
        s[a, a + 1] = w
        s[a + 1, a] = -w
    d = np.zeros(2 * k + 1)
    d[0] = 1.0
    d[1::2] = 1.0
    de = d.copy()
    de[0] = 0.0
    return s, d, de


def check_frequencies(frequencies: tuple[float, ...]) -> None:
    """(S, D) is observable exactly when the frequencies are distinct and non-zero."""
    seen: dict[float, int] = {}
    for n, w in enumerate(frequencies):
        if w == 0:
            raise ModelError(f"frequencies[{n}]", "frequency 0 is unobservable: it duplicates the constant "
                                                  "d_i^0 (S - L D keeps an eigenvalue at 0 for every L)")
        if w < 0:
            raise ModelError(f"frequencies[{n}]", f"must be > 0 (got {w:g}); sin(-w t) is a sinusoid of frequency w")
        if w in seen:
            raise ModelError(f"frequencies[{n}]", f"frequency {w:g} repeats frequencies[{seen[w]}]: "
                                                  "a repeated frequency is unobservable")
        seen[w] = n


def default_poles(dim: int) -> np.ndarray:
    """-2, -3, ..., -(dim + 1): distinct, real, a few times faster than the coupling."""
    return -np.arange(2.0, dim + 2.0)


def design_gain(frequencies: tuple[float, ...], poles: np.ndarray | None = None) -> np.ndarray:
    """L with eig(S - L D) = poles (single output: the placement is unique)."""
    check_frequencies(frequencies)
    s, d, _ = observer_matrices(frequencies)
    dim = s.shape[0]
    poles = default_poles(dim) if poles is None else np.asarray(poles, dtype=float)
    if poles.shape != (dim,):
        raise ModelError("poles", f"must have {dim} entries, one per observer state (got {poles.size})")
    if np.any(poles >= 0):
        raise ModelError("poles", f"must all be < 0 (got {', '.join(f'{p:g}' for p in poles)})")
    if len(set(poles.tolist())) != dim:
        raise ModelError("poles", "must be distinct (a single-output observer cannot place a repeated pole)")
    return _interpolated_gain(tuple(float(w) for w in frequencies), poles)


def _interpolated_gain(frequencies: tuple[float, ...], poles: np.ndarray) -> np.ndarray:
    """The unique L of a single-output observer, in closed form (no scipy.signal: 1.6 s and ~70 MB per agent).

    By the determinant lemma, det(sI - S + L D) = a(s) + L_0 prod_m (s^2 + w_m^2)
    + sum_n (s L_2n+1 + w_n L_2n+2) s prod_{m != n} (s^2 + w_m^2), with a(s) = det(sI - S).
    Matching p(s) = prod (s - pole) at s = 0 gives L_0; at s = i w_n, where every other
    term vanishes, the pair (L_2n+1, L_2n+2).
    """
    def p(x: complex) -> complex:
        return complex(np.prod([x - q for q in poles]))

    w2 = [w * w for w in frequencies]
    gain = np.empty(2 * len(frequencies) + 1)
    gain[0] = p(0).real / float(np.prod(w2))
    for n, w in enumerate(frequencies):
        rest = float(np.prod([v - w2[n] for m, v in enumerate(w2) if m != n]))
        c = p(1j * w) / (1j * w * rest)          # = i w L_2n+1 + w L_2n+2
        gain[1 + 2 * n], gain[2 + 2 * n] = c.imag / w, c.real / w
    return gain


def check_gain(frequencies: tuple[float, ...], gain: np.ndarray) -> np.ndarray:
    """Eigenvalues of S - L D; refuses a gain that does not make it Hurwitz."""
    check_frequencies(frequencies)
    s, d, _ = observer_matrices(frequencies)
    gain = np.asarray(gain, dtype=float)
    if gain.shape != (s.shape[0],):
        raise ModelError("gain", f"must have {s.shape[0]} entries (2 k + 1 for k = {len(frequencies)} "
                                 f"frequencies), got {gain.size}")
    eig = np.linalg.eigvals(s - np.outer(gain, d))
    if np.max(eig.real) >= -1e-9:
        raise ModelError("gain", f"S - L D is not Hurwitz: eigenvalues {format_eigenvalues(eig)}")
    return eig


def format_eigenvalues(eig: np.ndarray) -> str:
    """Eigenvalues as ``check`` prints them, sorted, 3 digits."""
    parts = []
    for e in sorted(np.asarray(eig, dtype=complex), key=lambda z: (z.real, z.imag)):
        parts.append(f"{e.real:.3g}" if abs(e.imag) < 1e-12 else f"{e.real:.3g}{e.imag:+.3g}j")
    return "(" + ", ".join(parts) + ")"


@dataclass(frozen=True)
class Observer:
    """A designed or checked observer: matrices, gain and compensation time."""

    frequencies: tuple[float, ...]
    gain: np.ndarray
    compensate_from: float = 0.0

    def __post_init__(self) -> None:
        s, d, de = observer_matrices(self.frequencies)
        object.__setattr__(self, "S", s)
        object.__setattr__(self, "D", d)
        object.__setattr__(self, "De", de)
        object.__setattr__(self, "A", s - np.outer(self.gain, d))

    @property
    def dim(self) -> int:
        """The observer's dimension, 2k + 1."""
        return 2 * len(self.frequencies) + 1

    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of S - L D."""
        return np.linalg.eigvals(self.A)
