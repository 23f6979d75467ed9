"""The agent's constants, defined once (the runtime, the batch stepper and the node read them here)."""

#: The key of the plant's output among an agent's inputs (neighbours are ids >= 1).
PLANT = -1
#: Whole states are checked for divergence every this many steps (lambda and z every step).
FULL_CHECK_EVERY = 64
#: An agent that nobody outside its process reads still publishes every this many steps (agents
#: of a batch take turns), so a late reader finds a recent sample; it looks for new readers then.
IDLE_PUBLISH_EVERY = 64
#: A neighbour silent (or without liveliness) this long shows STALE on /diagnostics.
STALE_AFTER_S = 2.0
#: A neighbour without liveliness this long, that had not said it was done or leaving, is warned
#: about (the lockstep failure comes at ``protocol.LOST_GRACE_S``); a clean end is never warned of.
LOST_WARN_AFTER_S = 1.0
#: Coupling history when a recorder reads too: this many samples may wait for it.
RECORDED_DEPTH = 4096
#: Realtime: a run's start_time may lie at most this far ahead of the clock.
MAX_START_LEAD_S = 3600.0
#: Foreign publishers are looked for on every this many diagnostics rounds (1 s each).
FOREIGN_CHECK_EVERY = 5
#: An agent's set of foreign publishers is bounded, whatever joins the graph.
MAX_FOREIGN = 64
#: Test-only delayed samples held at most (bounded, whatever arrives; beyond, they count as injected loss).
MAX_DELAYED = 10_000
#: A neighbour never heard from whose samples (this many at least) all fail the key check this long
#: has another key (a split run started with mismatched --auth-key files): the run fails, naming it.
#: A lockstep neighbour sends its step 0 and waits, so one sample is all there is to see.
UNVERIFIED_AFTER_S = 5.0
UNVERIFIED_SAMPLES = 1

#: Telemetry is for people and the monitor, so it never throttles the coupling: an agent sends
#: at most every TELEMETRY_MIN_PERIOD_S, and the whole network at most TELEMETRY_BUDGET_HZ.
TELEMETRY_MIN_PERIOD_S = 0.02
TELEMETRY_BUDGET_HZ = 200.0


def telemetry_period(n_agents: int) -> float:
    """Shortest wall-clock time between two telemetry messages of one agent in a network of n."""
    return max(TELEMETRY_MIN_PERIOD_S, n_agents / TELEMETRY_BUDGET_HZ)
