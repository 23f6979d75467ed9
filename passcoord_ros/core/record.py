"""The run record: one CSV row per agent per step, written as the run goes.

Rows are complete lines or nothing: a reader drops a torn last line, so a
record cut short by Ctrl-C or a crash is still well-formed. Floats are written
with ``repr`` so a value read back is bit-identical to the one computed.
"""
from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Iterable, Iterator, Mapping, TextIO

import numpy as np

from .agent import AgentModel

AGENT_COLUMNS = ("step", "t", "agent", "y", "lambda", "z", "u", "d", "d0_hat", "disturbed", "compensating")
COLUMNS = AGENT_COLUMNS[:4] + ("y_star",) + AGENT_COLUMNS[4:]


def agent_row(model: AgentModel, step: int, t: float, s: np.ndarray, y: float | None = None) -> str:
    """The CSV line (without y_star) of agent ``model`` at step ``step`` (``y``: a measured output)."""
    tel = model.telemetry(t, s, y)
    nx = model.plant.n_states
    return (f"{step},{float(t)!r},{model.id},{float(tel.y)!r},{float(s[nx])!r},{float(s[nx + 1])!r},"
            f"{float(tel.u)!r},{float(tel.d)!r},{float(tel.d0_hat)!r},{int(tel.disturbed)},{int(tel.compensating)}\n")


def with_y_star(line: str, y_star: float) -> str:
    """Insert the y_star column after y (the fourth field)."""
    fields = line.split(",", 4)
    return ",".join(fields[:4]) + f",{float(y_star)!r}," + fields[4]


class RecordWriter:
    """Buffered CSV writer; ``close()`` (also on interrupt) leaves only whole lines."""

    def __init__(self, path: Path | str, columns: Iterable[str] = AGENT_COLUMNS, flush_every: int = 256) -> None:
        self.path = Path(path)
        self._file: TextIO = open(self.path, "w", encoding="utf-8", newline="")
        self._file.write(",".join(columns) + "\n")
        self._file.flush()
        self._pending = 0
        self._flush_every = flush_every

    def write(self, line: str) -> None:
        """Append one CSV line."""
        self._file.write(line)
        self._pending += 1
        if self._pending >= self._flush_every:
            self._file.flush()
            self._pending = 0

    def close(self) -> None:
        """Flush and close the record."""
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> "RecordWriter":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def complete_lines(path: Path) -> list[str]:
    """The lines of ``path`` that end in a newline (a torn last line is dropped)."""
    return list(_iter_complete(Path(path)))


def _iter_complete(path: Path) -> Iterator[str]:
    """Stream the newline-terminated lines of ``path``; a torn last line is skipped."""
    with open(path, encoding="utf-8", newline="") as f:
        for line in f:
            if line.endswith("\n") and line.strip():
                yield line


def last_complete_line(path: Path, chunk: int = 4096) -> str | None:
    """The last newline-terminated line, read from the end (records can be large)."""
    with open(path, "rb") as f:
        f.seek(0, 2)
        size = f.tell()
        tail = b""
        pos = size
        while pos > 0:
            step = min(chunk, pos)
            pos -= step
            f.seek(pos)
            tail = f.read(step) + tail
            body = tail[:tail.rfind(b"\n")] if b"\n" in tail else b""
            if b"\n" in body or (pos == 0 and body):
                return body.rsplit(b"\n", 1)[-1].decode("utf-8") + "\n"
    return None


class _Part:
    """One agent's part file read a row at a time: its agent, the current row's step and line."""

    __slots__ = ("agent", "step", "line", "_lines", "_file")

    def __init__(self, path: Path) -> None:
        self._file = open(path, encoding="utf-8", newline="")
        self._lines = iter(self._file)
        self.agent, self.step, self.line = -1, -1, None
        next(self._lines, None)  # header
        if self.advance():
            self.agent = int(self.line.split(",", 3)[2])

    def advance(self) -> bool:
        """The next complete row (a torn last line and blank lines skipped); False at the end."""
        for line in self._lines:
            if line.endswith("\n") and line.strip():
                self.line, self.step = line, int(line[:line.index(",")])
                return True
        self.line = None
        self._file.close()
        return False

    def close(self) -> None:
        self._file.close()


def _insert_y_star(line: str, y_star: str) -> str:
    """``line`` with ``y_star`` (",<repr>") after its fourth field."""
    i = line.index(",", line.index(",", line.index(",", line.index(",") + 1) + 1) + 1)
    return line[:i] + y_star + line[i:]


def _raise_file_limit(n: int) -> None:
    """Let this process hold ``n`` more files open (a record of 1024 agents has 1024 parts)."""
    try:
        import resource
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        if soft != resource.RLIM_INFINITY and soft < n + 64:
            resource.setrlimit(resource.RLIMIT_NOFILE,
                               (n + 64 if hard == resource.RLIM_INFINITY else min(n + 64, hard), hard))
    except (ImportError, ValueError, OSError):
        pass


def _open_parts(paths: list[Path]) -> list[_Part]:
    """The parts with rows, open, in (agent, given order) order."""
    _raise_file_limit(len(paths))
    parts: list[_Part] = []
    try:
        for path in paths:
            parts.append(_Part(path))
    except BaseException:
        for part in parts:
            part.close()
        raise
    return sorted((p for p in parts if p.line is not None), key=lambda p: p.agent)   # stable: given order kept


def _write_steps(f: TextIO, live: list[_Part], y_star: Mapping[int, float], cut: int) -> int:
    """Write the parts' rows up to step ``cut``, a step at a time in agent order (no heap, O(rows))."""
    kept = 0
    tags = {p.agent: f",{float(y_star[p.agent])!r}" for p in live if p.agent in y_star}   # once, not per row
    step = min((p.step for p in live), default=cut + 1)
    while live and step <= cut:
        rows, nxt, ended = [], None, False
        for p in live:
            ys = tags.get(p.agent)
            while p.line is not None and p.step <= step:
                if ys is not None:
                    rows.append(_insert_y_star(p.line, ys))
                ended = not p.advance() or ended
            if p.line is not None and (nxt is None or p.step < nxt):
                nxt = p.step
        f.writelines(rows)
        kept += len(rows)
        if ended:
            live = [p for p in live if p.line is not None]
        step = nxt if nxt is not None else cut + 1
    return kept


def merge_records(parts: Iterable[Path], out: Path, y_star: Mapping[int, float],
                  rectangular: Iterable[int] | None = None) -> int:
    """Merge per-agent records (each in step order) into one sorted by (step, agent).

    Adds y_star; streams, so memory does not grow with the run. Returns the rows written.
    The record ends at the last step every agent of ``rectangular`` (default: all of
    ``y_star``) reached; an agent outside it (one that left) keeps its rows to its end.
    """
    parts = list(parts)
    last: dict[int, int] = {}
    for part in parts:
        line = last_complete_line(part)
        if line and not line.startswith("step,"):
            fields = line.split(",", 3)
            agent = int(fields[2])
            last[agent] = max(last.get(agent, -1), int(fields[0]))
    # Cut at the last step every agent reached: an interrupted run stays rectangular.
    square = list(y_star if rectangular is None else rectangular)
    cut = min(last.get(a, -1) for a in square) if square else -1
    with open(out, "w", encoding="utf-8", newline="") as f:
        f.write(",".join(COLUMNS) + "\n")
        live = _open_parts(parts)
        try:
            kept = _write_steps(f, live, y_star, cut)
        finally:
            for p in live:
                p.close()
    return kept


def read_record(path: Path | str) -> dict[str, np.ndarray]:
    """Columns of a record as arrays (``agent`` and ``step`` as ints)."""
    reader = csv.DictReader(io.StringIO("".join(complete_lines(Path(path)))))
    data: dict[str, list[str]] = {k: [] for k in reader.fieldnames or ()}
    for row in reader:
        for k, v in row.items():
            data[k].append(v)
    out = {}
    for k, v in data.items():
        out[k] = np.array(v, dtype=int if k in ("step", "agent", "disturbed", "compensating") else float)
    return out
