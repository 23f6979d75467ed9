"""Fast DDS settings every passcoord process applies to itself before ``rclpy.init``.

Two choices, one profile file (``FASTRTPS_DEFAULT_PROFILES_FILE``) that carries them:

- **Bounded readers** (``fastdds_profile.xml``): every reader keeps at most
  :data:`READER_MAX_SAMPLES` samples, allocated per sample and freed on take, so what a
  flood on a neighbour's topic can pin is a few samples, not every one it sends. Not for
  the nodes that must hold what they have not written yet (the recorder, the Foxglove
  bridge).
- **Localhost over UDP alone** (``fastdds_localhost.xml``): where discovery is
  ``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST`` (spawn's default), the process takes it as
  this profile says instead of as rmw_fastrtps does: UDP on 127.0.0.1 only, localhost as
  the initial peer, no multicast, 32 participants a host, and no shared memory. rmw's own
  LOCALHOST adds Fast DDS's shared-memory transport, which no setting takes away
  (``FASTDDS_BUILTIN_TRANSPORTS`` is ignored there), and that transport misbehaves on a
  loaded host; see :func:`configure`.

``fastdds_profile_localhost.xml`` is the two together. A user's own
``FASTRTPS_DEFAULT_PROFILES_FILE`` wins: the process then changes nothing (the user's
file decides transports and memory), and discovery stays as the environment says.
"""
from __future__ import annotations

import os
from pathlib import Path

_HERE = Path(__file__).parent
#: Bounded readers and writers that announce again within 100 ms.
PROFILE = _HERE / "fastdds_profile.xml"
#: The localhost participant over UDP alone.
LOCALHOST_PROFILE = _HERE / "fastdds_localhost.xml"
#: Both.
PROFILE_LOCALHOST = _HERE / "fastdds_profile_localhost.xml"
#: The most samples a bounded reader holds.
READER_MAX_SAMPLES = 4
#: The discovery range the localhost profile stands for, and what the process asks rcl for instead.
RANGE_VARIABLE, LOCALHOST, INSTEAD = "ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST", "SYSTEM_DEFAULT"


def configure(bound_readers: bool = True, environ=os.environ) -> Path | None:
    """Point Fast DDS at the profile this process needs; the file used (None: the user's own).

    Why not shared memory. Fast DDS 2.14's shared-memory transport keeps each
    participant's port, and the state of the readers listening on it, in ``/dev/shm``,
    where it outlives a killed process, and it guards them with locks that time out after
    1 s. A writer that opens a live reader's port finds it "not healthy" when the reader's
    listening thread did not wake within that second, removes it and creates a new one
    that the reader never listens on: matched, and nothing written is delivered. That is
    what runs of the test suite on a loaded 2-core host showed (a lockstep agent that
    never heard from one neighbour while it heard the others; a parameter service
    discovered and never answering; processes that never finished starting). A UDP
    socket is never shared and dies with its process.

    Parameters
    ----------
    bound_readers : bool
        Bound every reader's memory (not for the recorder and the Foxglove bridge).
    environ : mapping
        The environment to set (the process's own by default), before ``rclpy.init``.
    """
    if environ.get("FASTRTPS_DEFAULT_PROFILES_FILE"):
        return None
    localhost = environ.get(RANGE_VARIABLE) == LOCALHOST
    if localhost:
        environ[RANGE_VARIABLE] = INSTEAD      # rcl then leaves the participant as the profile has it
    if bound_readers:
        # keep the profile's memory policy (rmw would replace it with PREALLOCATED_WITH_REALLOC)
        environ.setdefault("RMW_FASTRTPS_USE_QOS_FROM_XML", "1")
    profile = {(True, True): PROFILE_LOCALHOST, (True, False): PROFILE,
               (False, True): LOCALHOST_PROFILE}.get((bound_readers, localhost))
    if profile is not None:
        environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(profile)
    return profile


def may_use_shared_memory(environ=os.environ) -> bool:
    """Whether processes started with ``environ`` may use Fast DDS's shared memory (and leave files in /dev/shm).

    They do not when :func:`configure` will give them the localhost profile: LOCALHOST discovery
    and no profile of the user's own. A run's supervisor cleans /dev/shm after a run only when they may:
    otherwise the files made meanwhile are other programs', which it must not touch.
    """
    return bool(environ.get("FASTRTPS_DEFAULT_PROFILES_FILE")) or environ.get(RANGE_VARIABLE) != LOCALHOST
