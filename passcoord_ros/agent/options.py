"""An agent's options, from its checked parameter values (ROS-free)."""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from pathlib import Path

from ..core.errors import PasscoordError, UsageError
from ..core.files import read_key
from ..protocol import scenario_run_id
from .bundle import parse_layout
from .constants import MAX_START_LEAD_S


@dataclass
class AgentOptions:
    """How one agent runs: mode, outputs, timeouts, faults to inject (see ``node_params.AGENT``)."""

    mode: str = "lockstep"                # or "realtime"
    record_dir: Path | None = None
    telemetry_every: int = 5
    record_every: int = 1                 # write every this many steps to the record (and the last)
    speed: float = 1.0                    # realtime: simulated seconds per wall second
    start_timeout: float = 30.0           # neighbours must appear within this
    stall_timeout: float = 30.0           # lockstep: no step for this long is a failure
    drop_after: float = 0.0               # realtime: drop a lost neighbour after this (0: never)
    join: bool = False                    # realtime: take the step from the neighbours (restart/join)
    start_time: float = 0.0               # realtime: wall-clock time of step 0 (0: this agent's own start)
    start_together: bool = False          # realtime: step 0 once every agent has marked its barrier (StartGate)
    priority: int = 0                     # realtime: SCHED_FIFO priority of the process (0: normal)
    key: bytes | None = None
    drop_probability: float = 0.0         # test-only: discard this share of incoming coupling
    delay_s: float = 0.0                  # test-only: extra delay of incoming coupling (realtime)
    leave_at: float = 0.0                 # announce "leaving" and stop at this simulated time (0: never)
    watch_scenario: bool = False          # realtime: reload the scenario file when it changes
    seed: int = 0
    run_id: int = 0                       # the run's identity, shared by all its agents
    extra_readers: int = 0                # readers beyond the neighbours the start waits for (a recorder)
    telemetry_readers: int = 0            # readers of the telemetry the start waits for (the monitor, a recorder)
    self_served: bool = False             # the process's own loop takes the coupling (hotpath.CouplingLoop)
    intra_process: bool = True            # lockstep, self-served: co-located neighbours via LocalBus
    batch: bool = True                    # lockstep, self-served: the process's agents step as one batch
    bundle_layout: tuple[tuple[int, ...], ...] = ()   # lockstep, batched: processes that send each other bundles
    delay_steps: int = 0                  # lockstep: step k with the neighbours' values of step k - K

    @property
    def lockstep(self) -> bool:
        """True in lockstep mode, False in realtime."""
        return self.mode == "lockstep"


def options_from(p: dict, scn) -> AgentOptions:
    """An agent's options from its checked parameter values (:data:`node_params.AGENT`) and scenario."""
    lead = p["start_time"] - time.time()
    if lead > MAX_START_LEAD_S:   # a step grid that far off would hold the agent without a word
        raise UsageError(f"parameter start_time: {lead:.0f} s ahead of this host's clock "
                         f"(at most {MAX_START_LEAD_S:g} s)")
    if p["start_together"] and not p["record_dir"] and p["mode"] == "realtime":
        raise UsageError("parameter start_together: needs record_dir (the agents' marks go there)")
    layout = parse_layout(p["bundle_layout"], scn.ids)
    if layout and p["mode"] != "lockstep":
        raise UsageError("parameter bundle_layout: lockstep only (realtime agents step on their own clocks)")
    if p["neighbour_delay_steps"] and (p["mode"] != "lockstep" or layout):
        raise UsageError("parameter neighbour_delay_steps: lockstep without bundle_layout only (a realtime agent's "
                         "values are as old as they come; bundles carry one step)")
    return AgentOptions(
        mode=p["mode"], record_dir=Path(p["record_dir"]) if p["record_dir"] else None,
        telemetry_every=p["telemetry_every"] or max(1, round(0.05 / scn.dt)), record_every=p["record_every"],
        speed=p["speed"], start_timeout=p["start_timeout"], stall_timeout=p["stall_timeout"],
        drop_after=p["drop_after"], join=p["join"], start_time=p["start_time"], priority=p["priority"],
        start_together=p["start_together"],
        key=read_key(p["auth_key_file"]) if p["auth_key_file"] else None,
        drop_probability=p["drop_probability"], delay_s=p["delay_s"], leave_at=p["leave_at"],
        watch_scenario=p["watch_scenario"], seed=scn.seed, extra_readers=p["extra_readers"],
        telemetry_readers=p["telemetry_readers"],
        run_id=p["run_id"] if p["run_id"] >= 0 else scenario_run_id(scn.name),
        bundle_layout=layout, delay_steps=p["neighbour_delay_steps"])


def process_options(p: dict, scn) -> tuple[list[int], AgentOptions, str]:
    """A process's agent ids, their options and its executor, from its checked values; ids checked.

    ``agent_ids`` (``[0]``: none) or else ``agent_id``; each must be an agent of ``scn``
    (:class:`PasscoordError` otherwise).
    """
    ids = [v for v in p["agent_ids"] if v] or ([p["agent_id"]] if p["agent_id"] else [])
    if not ids:
        raise PasscoordError("parameter agent_id (or agent_ids) is required")
    known = set(scn.ids)
    for agent_id in ids:
        if agent_id not in known:
            raise PasscoordError(f"parameter agent_id: {agent_id} is not in {scn.path.name} "
                                 f"(agents: {list(scn.ids)})")
    opts = options_from(p, scn)
    executor = p["executor"]
    opts.self_served = executor == "waitset"
    opts.intra_process = p["intra_process"]
    opts.batch = p["batch"]
    return ids, opts, executor


def agent_options(p: dict, scn, agent_id: int, process: AgentOptions) -> AgentOptions:
    """Agent ``agent_id``'s options from values of its own (a params-file section), within its process's.

    The agents of one process share its mode (:class:`UsageError` otherwise) and how the
    process serves them (``self_served``, ``intra_process``, ``batch``: the process's).
    """
    mine = options_from(p, scn)
    if mine.mode != process.mode:
        raise UsageError(f"parameter mode: agent_{agent_id} asks for {mine.mode}, its process runs "
                         f"{process.mode} (agents of one process share the mode)")
    return replace(mine, self_served=process.self_served, intra_process=process.intra_process, batch=process.batch)
