"""A run's bag without ROS: written by the recorder, read by ``plot``; ``rosbags`` does the CDR itself.

Any complete rosbag2 directory is read by its ``metadata.yaml``, whatever the
directory or its storage files are called (a directory named ``x.bag`` is a
ROS 2 bag here, never taken for a ROS 1 file).
"""
from __future__ import annotations

import contextlib
import time
from pathlib import Path

import numpy as np
import yaml

from .errors import PasscoordError, UsageError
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
        if _cut_off(Path(bag)):
            raise UsageError(f"{bag}: the recording did not finish (its recorder was killed?): the MCAP holds "
                             f"every complete chunk for a streaming reader; `mcap recover` makes it whole") from None
        raise UsageError(f"{bag}: not a readable rosbag2: {' '.join(str(exc).split())}") from None


def _cut_off(bag: Path) -> bool:
    """Whether ``bag`` still has the provisional metadata.yaml of :class:`BagWriter` (it never closed)."""
    try:
        info = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        return (info.get("custom_data") or {}).get("passcoord") == "recording"
    except (OSError, yaml.YAMLError, KeyError, TypeError, AttributeError):
        return False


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


#: A chunk is closed (written, complete, readable) once it holds this many bytes or this many seconds
#: of messages, whichever comes first: a recorder that is killed loses at most the open chunk.
CHUNK_BYTES = 256 * 1024
CHUNK_SECONDS = 1.0


#: The exit status of a recorder whose bag could not be written to the end (the run went on).
BAG_INCOMPLETE = 4
#: A bag holds about this many bytes per agent per step (its coupling sample and its share of
#: telemetry, status and the monitor's topics, with MCAP's overhead): 195 measured (inventory, 10 s).
BAG_BYTES_PER_AGENT_STEP = 200
#: The recorder's budget beyond twice that estimate (/rosout, /diagnostics, plant topics, a slow start).
BAG_BUDGET_EXTRA_BYTES = 8_000_000


def bag_budget(scn) -> int:
    """The most bytes the recorder writes for run ``scn``: twice the estimate plus 8 MB.

    ``spawn --bag`` checks that much is free before anything starts, and the recorder stops
    writing there (what comes after is counted), so no flood it admits fills the disk.
    """
    return 2 * BAG_BYTES_PER_AGENT_STEP * (scn.steps + 1) * len(scn.ids) + BAG_BUDGET_EXTRA_BYTES


class BagFailed(PasscoordError):
    """The bag cannot be written (disk full, I/O error); the text is the one line naming the bag."""


class BagWriter:
    """A rosbag2 (MCAP storage) written so that what it wrote stays readable if the writer dies.

    ``rosbags`` writes the MCAP; on top of it every schema and channel is also written as a
    top-level record as soon as it is added (rosbags keeps them in the first chunk, which a
    crash would lose), and chunks are closed and flushed every :data:`CHUNK_BYTES` or
    :data:`CHUNK_SECONDS`. A file cut off by a crash is thus a valid MCAP data section up to
    its last complete chunk, which any streaming MCAP reader reads; only the summary, the
    footer and the final ``metadata.yaml`` are missing (a provisional one is written at
    open, so the directory is a rosbag2 from the start).

    Parameters
    ----------
    path : Path
        The bag directory; it must not exist.
    """

    def __init__(self, path: Path) -> None:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
        self.path = Path(path)
        self.count = 0              # messages written
        self.complete = 0           # of them, those in closed chunks (on disk, readable after a crash)
        self._store = get_typestore(Stores.ROS2_JAZZY)
        self._writer = Writer(self.path, version=9, storage_plugin=StoragePlugin.MCAP)
        self._guard(self._writer.open)
        self._storage = self._writer.storage
        self._top = (0, 0)                 # schemas, channels already written at top level
        self._chunk_opened = time.monotonic()
        self._guard(self._provisional_metadata)

    def _guard(self, fn, *args):
        try:
            return fn(*args)
        except OSError as exc:
            raise BagFailed(f"bag: {self.path}: cannot write: {exc.strerror or exc} (the MCAP is readable up to "
                            f"its last complete chunk, {self.complete} of {self.count} messages)") from None

    def connection(self, topic: str, msgtype: str, qos: list | tuple = ()):
        """Register ``topic`` of ``msgtype``, offered with the rosbags ``Qos`` profiles ``qos``."""
        conn = self._writer.add_connection(topic, msgtype, typestore=self._store, offered_qos_profiles=list(qos))
        self._guard(self._write_top_level)
        return conn

    def _write_top_level(self) -> None:
        from rosbags.rosbag2.storage_mcap import write_channel, write_schema
        st = self._storage
        n_schemas, n_channels = self._top
        for schema in st.schemas[n_schemas:]:
            write_schema(st.bio, schema)
        for channel in st.channels[n_channels:]:
            write_channel(st.bio, channel, st.schemas)
        self._top = (len(st.schemas), len(st.channels))
        st.bio.flush()

    def write(self, conn, stamp_ns: int, data: bytes) -> None:
        """Write one serialized message; closes the chunk when it is full or old."""
        self._guard(self._writer.write, conn, stamp_ns, data)
        self.count += 1
        if self._storage.chunk.bio.tell() >= CHUNK_BYTES:
            self._guard(self._close_chunk)

    def tick(self) -> None:
        """Close the open chunk if it is older than :data:`CHUNK_SECONDS` (call this now and then)."""
        if self._storage.chunk.msgs and time.monotonic() - self._chunk_opened >= CHUNK_SECONDS:
            self._guard(self._close_chunk)

    def _close_chunk(self) -> None:
        self._storage.close_chunk()
        self._storage.bio.flush()
        self._chunk_opened = time.monotonic()
        self.complete = self.count

    def _provisional_metadata(self) -> None:
        info = {"version": 9, "storage_identifier": "mcap", "relative_file_paths": [self._storage.path.name],
                "duration": {"nanoseconds": 0}, "starting_time": {"nanoseconds_since_epoch": 0},
                "message_count": 0, "topics_with_message_count": [], "compression_format": "",
                "compression_mode": "", "files": [], "custom_data": {"passcoord": "recording"},
                "ros_distro": "rosbags"}
        (self.path / "metadata.yaml").write_text(yaml.safe_dump({"rosbag2_bagfile_information": info}))

    def close(self) -> None:
        """Finish the MCAP (summary, footer) and write metadata.yaml; raises :class:`BagFailed`."""
        try:
            self._guard(self._writer.close)
        except BagFailed:
            with contextlib.suppress(Exception):
                self._storage.bio.close()
            raise

    def abort(self) -> None:
        """Close the file without its summary (after a failure): what is written stays."""
        with contextlib.suppress(Exception):
            self._storage.bio.close()
