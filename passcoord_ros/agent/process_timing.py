"""When one agent process started, was built, stepped and ended (ROS-free): ``timing_<first id>.json``.

:class:`ProcessTiming` keeps wall-clock times and the process's CPU seconds at each stage
and writes them, replacing the file atomically, into the run's record directory. Read by
``passcoord bench`` (start-up, stepping and teardown of a large process, ``bench/network.py``);
spawn ignores it.
"""
from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Iterable


class ProcessTiming:
    """The stages of one process of agents ``ids``, written to ``record_dir`` (None: kept, not written)."""

    def __init__(self, record_dir: Path | None = None, ids: Iterable[int] = ()) -> None:
        """Start the record with when this process started (wall clock, from /proc)."""
        self.record_dir, self.ids = record_dir, tuple(ids)
        #: stage -> wall-clock time, ``cpu_<stage>`` -> CPU seconds, and the process's pid and size
        self.stages: dict = {"process_start": process_start()}

    def built(self) -> None:
        """The process is built: its nodes and what steps them."""
        self.stages.update(built=time.time(), cpu_built=time.process_time())

    def stepped(self, runtimes: list) -> None:
        """The runtimes stepped to their end: the span of their stepping, and the CPU used so far."""
        self.stages.update(stepping_span(runtimes), cpu_stepped=time.process_time())

    def write(self, stage: str) -> None:
        """Mark ``stage`` now and write ``timing_<first id>.json`` (nothing without a directory or agents)."""
        if self.record_dir is None or not self.ids:
            return
        self.stages.update({stage: time.time(), f"cpu_{stage}": time.process_time()}, pid=os.getpid(),
                           agents=len(self.ids))
        path = Path(self.record_dir) / f"timing_{min(self.ids)}.json"
        try:
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(self.stages))
            tmp.replace(path)
        except OSError:
            pass


def process_start() -> float:
    """When this process started (wall clock, from /proc), or now where /proc cannot say."""
    try:
        ticks = int(open("/proc/self/stat").read().rsplit(")", 1)[1].split()[19])
        boot = next(float(line.split()[1]) for line in open("/proc/stat") if line.startswith("btime"))
        return boot + ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, StopIteration):
        return time.time()


def stepping_span(runtimes: list) -> dict:
    """Wall-clock times of the first agent's start barrier and of the last agent's last step."""
    offset = time.time() - time.monotonic()
    started = [rt.t_start for rt in runtimes if rt.started]
    ended = [rt.t_end for rt in runtimes if rt.t_end]
    return {"stepping_from": offset + min(started) if started else None,
            "stepping_to": offset + max(ended) if ended else None}
