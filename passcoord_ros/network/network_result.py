"""The result of a network run: :class:`~.core.simulate.RunResult`'s signals plus the network's own figures.

``spawn_network`` returns it, so a notebook reads a ROS 2 run as it reads ``simulate``'s:
``y``, ``lam``, ``z``, ``u``, ``d``, ``d0_hat`` over the recorded steps, ``plot()``,
``to_dataframe()``, and the network's summary (:class:`~.run_summary.RunSummary`: ``mode``,
``steps_per_s``, ``rejected``, ``impostors``, ...).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.record import read_record
from ..core.simulate import RunResult
from .run_summary import RunSummary


def _read(name: str, doc: str, kind=None) -> property:
    """A read-only attribute of the result that is its summary's ``name``."""
    def get(self):
        value = getattr(self.run_summary, name)
        return kind(value) if kind else value
    return property(get, doc=doc)


@dataclass
class NetworkResult(RunResult):
    """A network run's signals (at the recorded steps, every agent's) and its :class:`RunSummary`.

    Beyond :class:`RunResult`: ``run_summary`` (the typed summary; :meth:`summary` is it as
    ``passcoord spawn --json``'s object), and from it ``mode``, ``steps_per_s``, ``wall_s``,
    ``rejected``, ``rejected_by_reason``, ``impostors``, ``other_runs``; ``record``, the merged
    record read (None: the summary alone).
    """

    run_summary: RunSummary | None = None
    record: Path | None = None
    recorded: dict[str, np.ndarray] = field(default_factory=dict, repr=False)   # u, d, d0_hat

    @property
    def _telemetry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.recorded["u"], self.recorded["d"], self.recorded["d0_hat"]

    steps = _read("steps", "The last step every agent reached.")
    max_abs_error = _read("max_abs_error", "max_i |y_i - y_i*| at each agent's last step.")
    converged = _read("converged", "Every agent ended within the scenario's tolerance of its optimum.")
    mode = _read("mode", "``lockstep`` or ``realtime``.")
    steps_per_s = _read("steps_per_s", "Steps per wall second of the agents' run.")
    wall_s = _read("wall_s", "Wall-clock seconds of the whole run.")
    rejected = _read("rejected", "Refused samples, all agents together.")
    rejected_by_reason = _read("rejected_by_reason", "Refused samples by reason.")
    impostors = _read("impostors", "Agents someone else wrote as (a list).", list)
    other_runs = _read("other_runs", "Other runs seen in the domain (a list).", list)

    def summary(self) -> dict:
        """The summary ``passcoord spawn --json`` prints (:meth:`RunSummary.to_dict`)."""
        return self.run_summary.to_dict()

    def to_dataframe(self):
        """One row per agent per recorded step: t, agent, y, y_star, lambda, z, u, d, d0_hat (pandas)."""
        df = super().to_dataframe()
        if "u" not in df:
            for name in ("u", "d", "d0_hat"):
                df[name] = self.recorded[name].ravel()
        return df


def _matrix(data: dict[str, np.ndarray], rows: np.ndarray, order: np.ndarray, column: str, shape) -> np.ndarray:
    return data[column][rows][order].reshape(shape)


def network_result(summary: RunSummary, record: Path | None, tolerance: float) -> NetworkResult:
    """The result of a run from its summary and merged record (``None``: the summary alone)."""
    ids = summary.ids
    y_star = np.asarray(summary.y_star, dtype=float)
    columns: dict[str, np.ndarray] = {}
    t = np.empty(0)
    if record is not None and Path(record).is_file():
        data = read_record(record)
        here = np.isin(data["agent"], ids)
        steps, counts = np.unique(data["step"][here], return_counts=True)
        common = steps[counts == len(ids)]               # steps every agent of the end recorded
        rows = np.flatnonzero(here & np.isin(data["step"], common))
        ids_arr = np.array(ids)
        sorter = np.argsort(ids_arr)
        position = sorter[np.searchsorted(ids_arr, data["agent"][rows], sorter=sorter)]   # in scenario order
        order = np.lexsort((position, data["step"][rows]))
        shape = (len(common), len(ids))
        t = _matrix(data, rows, order, "t", shape)[:, 0] if len(common) else t
        for name in ("y", "lambda", "z", "u", "d", "d0_hat"):
            columns[name] = _matrix(data, rows, order, name, shape)
    empty = np.empty((0, len(ids)))
    get = (lambda name: columns.get(name, empty))
    return NetworkResult(ids, t, get("y"), get("lambda"), get("z"), y_star, tolerance, run_summary=summary,
                         record=Path(record) if record else None, recorded={n: get(n) for n in ("u", "d", "d0_hat")})
