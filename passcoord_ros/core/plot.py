"""The paper's kind of figure from a run record: y_i(t), y_i* dashed, switch times marked."""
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
