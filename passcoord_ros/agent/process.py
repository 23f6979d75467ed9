"""How the agents of one process are wired (ROS-free): who batches, who shares the bus, who bundles.

An ``agent_node`` process runs one or several agents. :func:`plan_process` decides, once,
from the scenario, the process's agent ids and their options:

- whether they step as one batch (:mod:`passcoord_ros.agent.group`): lockstep, self-served,
  several agents, ``batch`` on, no delay (a delay steps them one by one) and no external
  plant (realtime agents keep their clocks);
- else whether they share an in-process bus (:class:`~passcoord_ros.nodes.hotpath.LocalBus`):
  several self-served agents with ``intra_process`` on;
- what the process sends and reads as bundles (:mod:`.bundle`; batched processes only);
- whether its agents share a :class:`~.start.StartGate` (realtime, started together).

The ROS adapter (``agent_node.AgentProcess``) and the test harness build their runtimes
(:meth:`ProcessPlan.runtime`), bus and batch stepper from the one :class:`ProcessPlan`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterable, Sequence

from ..core.errors import UsageError
from .bundle import ProcessBundles, process_bundles
from .options import AgentOptions
from .port import AgentPort
from .runtime import AgentRuntime
from .start import StartGate


@dataclass(frozen=True)
class Wiring:
    """One agent's place in its process: the runtime's ``local``, ``batched`` and ``bundled`` neighbours."""

    local: frozenset[int]       # in the process: read without the middleware (the bus or the batch)
    batched: frozenset[int]     # stepped in the same batch (no inbox, no message)
    bundled: frozenset[int]     # in other processes, read through bundles


@dataclass(frozen=True)
class ProcessPlan:
    """The wiring of the agents ``ids`` of one process (see :func:`plan_process`).

    ``batched``: they step as one batch; ``bus``: the ids that share the in-process bus
    (empty: none); ``bundles``: what the process sends and reads as bundles (None: none);
    ``gate``: the start gate all of them use (None: none).
    """

    ids: tuple[int, ...]
    batched: bool
    bus: frozenset[int]
    bundles: ProcessBundles | None
    gate: StartGate | None = field(default=None, compare=False)

    @property
    def batch(self) -> frozenset[int]:
        """The ids that step together, as one batch; empty when they step one by one."""
        return frozenset(self.ids) if self.batched else frozenset()

    def wiring(self, agent: int, neighbours: Iterable[int]) -> Wiring:
        """The wiring of ``agent``, one of this process's, whose neighbours are ``neighbours``."""
        batch = self.batch
        bundled = self.bundles.reached(agent, neighbours) if self.bundles else frozenset()
        return Wiring(self.bus or batch, batch, bundled)

    def runtime(self, scn, agent: int, opts: AgentOptions, port: AgentPort, **kwargs) -> AgentRuntime:
        """Agent ``agent``'s runtime, from the initial state of scenario ``scn``, wired as this plan says.

        ``port``: its side effects; ``kwargs``: the rest of :class:`~.runtime.AgentRuntime`'s
        (telemetry period, recording, clock, epoch, where).
        """
        model = scn.agent(agent)
        wiring = self.wiring(agent, (j for j, _ in model.neighbours))
        return AgentRuntime(model, scn.initial[agent].copy(), scn.dt, scn.steps, opts, port, local=wiring.local,
                            batched=wiring.batched, bundled=wiring.bundled, gate=self.gate, agents=len(scn.ids),
                            **kwargs)


def plan_process(scn, ids: Sequence[int], opts: AgentOptions, executor: str = "waitset") -> ProcessPlan:
    """How the agents ``ids`` of scenario ``scn`` are wired in one process run with ``opts``.

    ``executor`` names the process's executor in the message that refuses a ``bundle_layout``
    listing a process whose agents do not step as one batch (:class:`UsageError`).
    """
    several = opts.self_served and len(ids) > 1
    batched = (several and opts.lockstep and opts.batch and not opts.delay_steps   # a delay: one by one
               and not any(scn.agent(i).plant.external for i in ids))   # realtime agents keep their clocks
    bus = frozenset(ids) if several and opts.intra_process and not batched else frozenset()
    bundles = process_bundles(opts.bundle_layout, ids, {i: [j for j, _ in scn.agent(i).neighbours] for i in ids})
    if bundles is not None and not batched:
        raise UsageError(f"parameter bundle_layout: lists this process (agents {list(ids)}), whose agents do not "
                         f"step as one batch (batch:=false, executor:={executor}, or an external plant)")
    gate = (StartGate(opts.record_dir, opts.run_id, scn.ids)    # one per process: one look at the marks
            if opts.start_together and not opts.lockstep and opts.record_dir else None)
    return ProcessPlan(tuple(ids), batched, bus, bundles, gate)
