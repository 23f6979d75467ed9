"""Reading a recorded run (``spawn --bag``) without ROS: ``rosbags`` decodes the CDR itself.

Any complete rosbag2 directory is read by its ``metadata.yaml``, whatever the
directory or its storage files are called (a directory named ``x.bag`` is a
ROS 2 bag here, never taken for a ROS 1 file).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import UsageError
from .wire import TELEMETRY_FIELDS


def is_bag(path: Path | str) -> bool:
    """Whether ``path`` is a rosbag2 directory (it holds a ``metadata.yaml``)."""
    return (Path(path) / "metadata.yaml").is_file()


def bag_messages(bag: Path | str, suffixes: tuple[str, ...]):
    """Yield ``(topic, timestamp_ns, message)`` for the topics ending in one of ``suffixes``."""
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError
    from rosbags.typesys import Stores, get_typestore
    store = get_typestore(Stores.ROS2_JAZZY)
    try:
        with Reader(Path(bag)) as reader:
            conns = [c for c in reader.connections if c.topic.endswith(suffixes)]
            for conn, stamp, raw in reader.messages(connections=conns):
                yield conn.topic, stamp, store.deserialize_cdr(raw, conn.msgtype)
    except ReaderError as exc:
        raise UsageError(f"{bag}: not a readable rosbag2: {' '.join(str(exc).split())}") from None


def read_bag(bag: Path | str) -> dict[str, np.ndarray]:
    """A recorded run as record-like columns: t, agent, y (from telemetry), y_star."""
    rows: list[tuple[float, float, float]] = []
    y_star: list[float] = []
    for topic, _, msg in bag_messages(bag, ("/telemetry", "/y_star")):
        if topic.endswith("/y_star"):
            y_star = [float(v) for v in msg.data]
        elif len(msg.data) == len(TELEMETRY_FIELDS):
            tel = dict(zip(TELEMETRY_FIELDS, (float(v) for v in msg.data)))
            rows.append((tel["t"], tel["agent"], tel["y"]))
    rows.sort()
    data = {"t": np.array([r[0] for r in rows]), "agent": np.array([r[1] for r in rows]),
            "y": np.array([r[2] for r in rows])}
    ids = sorted(set(data["agent"].tolist()))
    if len(y_star) == len(ids):
        star = dict(zip(ids, y_star))
        data["y_star"] = np.array([star[a] for a in data["agent"]])
    return data
