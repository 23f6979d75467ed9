"""The figures: a run's (y_i(t), y_i* dashed, switch times marked) and the delay margin's (error against K)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .bag import is_bag, read_bag
from .record import read_record


def _first_switch(t: np.ndarray, flag: np.ndarray) -> float | None:
    """First time a 0/1 flag turns on after the start (None if never, or on from t = 0)."""
    on = np.flatnonzero(flag)
    return float(t[on[0]]) if on.size and on[0] > 0 else None


def plot_record(csv_path: Path | str, png_path: Path | str, title: str | None = None) -> None:
    """Draw the figure of a run from its CSV record, or from its bag (a directory with metadata.yaml).

    Parameters
    ----------
    csv_path : Path or str
        A record written by ``--record``, or a bag directory written by ``spawn --bag``.
    png_path : Path or str
        Where the PNG goes.
    title : str, optional
        The figure's title (default: the record's name).
    """
    from matplotlib.figure import Figure   # no pyplot: the caller's backend is left alone

    data = read_bag(csv_path) if is_bag(csv_path) else read_record(csv_path)
    if not data or "agent" not in data or data["agent"].size == 0:
        raise ValueError(f"{csv_path}: no rows to plot")
    fig = Figure(figsize=(8, 6.5))
    ax, ax_err = fig.subplots(2, 1, sharex=True, gridspec_kw={"height_ratios": [3, 1.4]})
    ids = sorted(set(data["agent"].tolist()))
    many = len(ids) > 12
    marks: dict[str, float] = {}
    for n, agent in enumerate(ids):
        sel = data["agent"] == agent
        t, y = data["t"][sel], data["y"][sel]
        color = f"C{n % 10}"
        ax.plot(t, y, color=color, lw=0.8 if many else 1.4, label=None if many else f"$y_{{{agent}}}$")
        if "y_star" in data:
            ystar = data["y_star"][sel][0]
            ax.axhline(ystar, color=color, ls="--", lw=0.8)
            ax_err.semilogy(t, np.maximum(np.abs(y - ystar), 1e-16), color=color, lw=0.8)
        for key, label in (("disturbed", "disturbance on"), ("compensating", "compensation on")):
            if key in data:
                when = _first_switch(t, data[key][sel])
                if when is not None:
                    marks[label] = min(marks.get(label, when), when)
    for n, (label, when) in enumerate(sorted(marks.items(), key=lambda kv: kv[1])):
        style = ":" if label.startswith("dist") else "-."
        for a in (ax, ax_err):
            a.axvline(when, color="0.3", ls=style, lw=1.0)
        ax.annotate(f"{label} ({when:g} s)", (when, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(3, -12 - 11 * n), textcoords="offset points", fontsize=8, color="0.3")
    ax.set_ylabel("output $y_i$  (dashed: $y_i^*$)")
    if not many:
        ax.legend(loc="best", fontsize=8, ncol=2)
    ax.set_title(title or Path(csv_path).stem)
    ax.grid(alpha=0.3)
    ax_err.set_ylabel(r"$|y_i - y_i^*|$")
    ax_err.set_xlabel("t [s]")
    ax_err.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)


def plot_margin(points: list[tuple[int, float, bool]], margin: int | None, png_path: Path | str,
                title: str, dt: float, simulated: int | None = None) -> None:
    """Draw the error at t_final against the delay K, the delay margin marked.

    Parameters
    ----------
    points : list of (K, error at t_final, settled)
        Delayed runs; a non-finite error (a diverged run) is drawn at the top, as a triangle.
    margin : int or None
        The linearization's margin in steps (a solid line; the unstable side shaded).
    png_path : Path or str
        Where the PNG goes.
    title : str
        The figure's title.
    dt : float
        The step, for the axis in seconds on top.
    simulated : int, optional
        The simulate bisection's margin (a dashed line).
    """
    from matplotlib.figure import Figure   # no pyplot: the caller's backend is left alone

    points = sorted(points)
    finite = [e for _, e, _ in points if np.isfinite(e) and e > 0]
    top = max(finite) * 10 if finite else 1.0
    fig = Figure(figsize=(7.5, 4.5))
    ax = fig.add_subplot()
    ks = np.array([k for k, _, _ in points], dtype=float)
    errs = np.array([e if np.isfinite(e) else top for _, e, _ in points])
    ax.semilogy(ks, np.maximum(errs, 1e-16), color="0.6", lw=0.8, zorder=1)
    for settled, style in ((True, dict(marker="o", color="C0", label="settles")),
                           (False, dict(marker="s", color="C3", label="does not settle"))):
        sel = [n for n, p in enumerate(points) if p[2] is settled and np.isfinite(p[1])]
        if sel:
            ax.semilogy(ks[sel], np.maximum(errs[sel], 1e-16), ls="none", zorder=3, **style)
    gone = [n for n, p in enumerate(points) if not np.isfinite(p[1])]
    if gone:
        ax.semilogy(ks[gone], errs[gone], ls="none", marker="^", color="C3", label="diverged", zorder=3)
    if margin is not None:
        ax.axvline(margin, color="k", lw=1.2, label=f"delay margin {margin} steps ({margin * dt:.4g} s)")
        ax.axvspan(margin + 0.5, max(ks.max() if ks.size else margin, margin) + 1, color="C3", alpha=0.06)
    if simulated is not None:
        ax.axvline(simulated, color="C2", ls="--", lw=1.2, label=f"simulate bisection {simulated} steps")
    ax.set_xlabel("delay K [steps]: every neighbour value K steps old")
    ax.set_ylabel(r"$\max_i |y_i - y_i^*|$ at $t_{final}$")
    secondary = ax.secondary_xaxis("top", functions=(lambda k: k * dt, lambda s: s / dt))
    secondary.set_xlabel("delay [s]")
    ax.set_title(title)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
