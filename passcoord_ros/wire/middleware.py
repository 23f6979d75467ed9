"""Fast DDS settings the nodes apply to themselves before ``rclpy.init``.

Readers keep at most :data:`READER_MAX_SAMPLES` samples each, allocated per
sample and freed on take (``fastdds_profile.xml``), so what a flood on a
neighbour's topic can pin is a few samples, not every one it sends. A user's
own ``FASTRTPS_DEFAULT_PROFILES_FILE`` wins (and so does its memory policy).
"""
from __future__ import annotations

import os
from pathlib import Path

PROFILE = Path(__file__).with_name("fastdds_profile.xml")
READER_MAX_SAMPLES = 4


def bound_reader_memory(environ=os.environ) -> bool:
    """Point Fast DDS at our reader profile unless the user has one; True when ours is used."""
    if environ.get("FASTRTPS_DEFAULT_PROFILES_FILE"):
        return False
    environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(PROFILE)
    # keep the profile's memory policy (rmw would replace it with PREALLOCATED_WITH_REALLOC)
    environ.setdefault("RMW_FASTRTPS_USE_QOS_FROM_XML", "1")
    return True
