"""Realtime scheduling of an agent process (opt-in): SCHED_FIFO for every thread, DDS's included."""
from __future__ import annotations

import os


def use_fifo(priority: int) -> str | None:
    """Run every thread of this process (and those it starts later) under SCHED_FIFO at ``priority``.

    Returns None, or why it could not be done (then nothing changed that matters: the
    process keeps the normal scheduler). Needs CAP_SYS_NICE or an ``rtprio`` limit of at
    least ``priority`` (``ulimit -r``).
    """
    param = os.sched_param(priority)
    try:
        for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
            os.sched_setscheduler(tid, os.SCHED_FIFO, param)
    except PermissionError:
        return f"SCHED_FIFO {priority} not permitted (needs CAP_SYS_NICE or ulimit -r >= {priority})"
    except (OSError, ValueError) as exc:
        return f"SCHED_FIFO {priority}: {exc}"
    return None
