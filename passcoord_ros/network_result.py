"""The result of a network run: :class:`~.core.simulate.RunResult`'s signals plus the network's own figures.

``spawn_network`` returns it, so a notebook reads a ROS 2 run as it reads ``simulate``'s:
``y``, ``lam``, ``z``, ``u``, ``d``, ``d0_hat`` over the recorded steps, ``plot()``,
``to_dataframe()``, and the network's ``mode``, ``steps_per_s``, ``rejected`` and ``impostors``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .core.record import read_record
from .core.simulate import RunResult


@dataclass
class NetworkResult(RunResult):
    """A network run's signals (at the recorded steps, every agent's) and its summary.

    Beyond :class:`RunResult`: ``mode``, ``steps_per_s``, ``wall_s``, ``rejected``,
    ``rejected_by_reason``, ``impostors``, ``other_runs`` and the whole summary as
    :meth:`summary` (``passcoord spawn --json``'s object). Indexing by name
    (``result["steps_per_s"]``) reads the summary.
    """

    mode: str = "lockstep"
    steps_per_s: float = 0.0
    wall_s: float = 0.0
    rejected: int = 0
    rejected_by_reason: dict[str, int] = field(default_factory=dict)
    impostors: list[int] = field(default_factory=list)
    other_runs: list[int] = field(default_factory=list)
    record: Path | None = None
    recorded: dict[str, np.ndarray] = field(default_factory=dict, repr=False)   # u, d, d0_hat
    facts: dict = field(default_factory=dict, repr=False)                       # the summary

    @property
    def _telemetry(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.recorded["u"], self.recorded["d"], self.recorded["d0_hat"]

    @property
    def steps(self) -> int:
        """The last step every agent reached."""
        return int(self.facts.get("steps", len(self.t) - 1))

    @property
    def max_abs_error(self) -> float:
        """max_i |y_i - y_i*| at each agent's last step."""
        return float(self.facts["max_abs_error"])

    @property
    def converged(self) -> bool:
        """Every agent ended within the scenario's tolerance of its optimum."""
        return bool(self.facts["converged"])

    def summary(self) -> dict:
        """The summary ``passcoord spawn --json`` prints."""
        return dict(self.facts)

    def __getitem__(self, name: str):
        """A field of the summary, by name."""
        return self.facts[name]

    def get(self, name: str, default=None):
        """A field of the summary, or ``default``."""
        return self.facts.get(name, default)

    def to_dataframe(self):
        """One row per agent per recorded step: t, agent, y, y_star, lambda, z, u, d, d0_hat (pandas)."""
        df = super().to_dataframe()
        if "u" not in df:
            for name in ("u", "d", "d0_hat"):
                df[name] = self.recorded[name].ravel()
        return df


def _matrix(data: dict[str, np.ndarray], rows: np.ndarray, order: np.ndarray, column: str, shape) -> np.ndarray:
    return data[column][rows][order].reshape(shape)


def network_result(summary: dict, record: Path | None, tolerance: float) -> NetworkResult:
    """The result of a run from its summary and merged record (``None``: the summary alone)."""
    ids = tuple(summary["ids"])
    y_star = np.asarray(summary["y_star"], dtype=float)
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
    return NetworkResult(ids, t, get("y"), get("lambda"), get("z"), y_star, tolerance,
                         mode=summary["mode"], steps_per_s=summary["steps_per_s"], wall_s=summary["wall_s"],
                         rejected=summary["rejected"], rejected_by_reason=summary["rejected_by_reason"],
                         impostors=summary.get("impostors", []), other_runs=summary.get("other_runs", []),
                         record=Path(record) if record else None,
                         recorded={n: get(n) for n in ("u", "d", "d0_hat")}, facts=summary)
