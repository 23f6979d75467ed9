"""The network's messages as std_msgs message objects, and their checks.

Coupling (``std_msgs/Float64MultiArray``), ``data`` =
``[agent, run, epoch, step, t, lambda, z]``, named in ``layout.dim[0].label``;
with authentication on, ``layout.dim[1].label`` = ``blake2b-256:<hex>``, the
MAC of :mod:`.signing` over the packed data (run and epoch included). What
``run`` and ``epoch`` mean and which samples an agent takes is
:mod:`.protocol`'s business.

The agents never build these objects for their own samples: they write and read
the serialized bytes (:mod:`.codec`, ROS-free). The objects here are for what
takes messages: the monitor, plant nodes, a stock publisher, tests.

Telemetry (``std_msgs/Float64MultiArray``), ``data`` in the order of
:data:`~.core.wire.TELEMETRY_FIELDS`, which ``layout.dim[0].label`` also spells out.
"""
from __future__ import annotations

import array
import math

from std_msgs.msg import Float64MultiArray, MultiArrayDimension

from .codec import BOUND_FIELDS, check_coupling, check_stamped_values, signer
from ..core.wire import COUPLING_FIELDS, TELEMETRY_FIELDS
from ..protocol import Rejected, Sample
from .signing import HMAC_PREFIX


def _layout(fields: tuple[str, ...]) -> MultiArrayDimension:
    return MultiArrayDimension(label=",".join(fields), size=len(fields), stride=len(fields))


def _values(agent: int, run: int, epoch: int, step: int, t: float, lam: float, z: float) -> tuple[float, ...]:
    return (float(agent), float(run), float(epoch), float(step), float(t), float(lam), float(z))


def encode_coupling(agent: int, run: int, epoch: int, step: int, t: float, lam: float, z: float,
                    key: bytes | None = None) -> Float64MultiArray:
    """One coupling sample; ``layout.dim[0].label`` names the fields, ``dim[1]`` carries the HMAC."""
    msg = Float64MultiArray()
    values = _values(agent, run, epoch, step, t, lam, z)
    msg.data = array.array("d", values)
    msg.layout.dim = [_layout(COUPLING_FIELDS)]
    if key is not None:
        msg.layout.dim.append(MultiArrayDimension(label=HMAC_PREFIX + signer(key).digest("coupling", values),
                                                  size=0, stride=0))
    return msg


def decode_coupling(msg: Float64MultiArray, expected_agent: int, run: int, key: bytes | None = None) -> Sample:
    """Validate a neighbour's coupling message (:func:`.codec.check_coupling`); raises :class:`Rejected`."""
    label = msg.layout.dim[-1].label if msg.layout.dim else ""
    mac = label[len(HMAC_PREFIX):] if label.startswith(HMAC_PREFIX) else ""
    return check_coupling(tuple(float(v) for v in msg.data), mac, expected_agent, run, key)


def _sign(msg: Float64MultiArray, kind: str, values, key: bytes | None) -> Float64MultiArray:
    if key is not None:
        msg.layout.dim.append(MultiArrayDimension(label=HMAC_PREFIX + signer(key).digest(kind, values)))
    return msg


def _check_mac(msg: Float64MultiArray, kind: str, values, key: bytes | None) -> None:
    """Raise ``Rejected('auth')`` unless ``msg`` carries this key's MAC of ``values`` (no key: nothing)."""
    if key is not None and not signer(key).verify(kind, values, _mac_of(msg)):
        raise Rejected("auth")


def _mac_of(msg: Float64MultiArray) -> str:
    """The MAC the last of two or more labels carries (after the prefix), or ''."""
    label = msg.layout.dim[-1].label if len(msg.layout.dim) > 1 else ""
    return label[len(HMAC_PREFIX):] if label.startswith(HMAC_PREFIX) else ""


def encode_telemetry(values: tuple[float, ...], key: bytes | None = None) -> Float64MultiArray:
    """A telemetry sample, ``values`` in the order of :data:`TELEMETRY_FIELDS` (named in the layout).

    ``run`` and ``epoch`` are among the fields; with ``key`` the MAC is ``layout.dim[1].label``.
    """
    msg = Float64MultiArray()
    msg.data = array.array("d", values)
    msg.layout.dim = [_layout(TELEMETRY_FIELDS)]
    return _sign(msg, "telemetry", tuple(float(v) for v in values), key)


def check_telemetry(msg: Float64MultiArray, agent: int, run: int, key: bytes | None = None) -> dict[str, float]:
    """Agent ``agent``'s telemetry of run ``run`` by name, or raise :class:`Rejected` (a counter key)."""
    if len(msg.data) != len(TELEMETRY_FIELDS):
        raise Rejected("length")
    values = tuple(float(v) for v in msg.data)
    if not all(math.isfinite(v) for v in values[:3]):
        raise Rejected("nonfinite")
    _check_mac(msg, "telemetry", values, key)
    tel = dict(zip(TELEMETRY_FIELDS, values))
    if tel["agent"] != agent:
        raise Rejected("sender")
    if tel["run"] != run:
        raise Rejected("run")
    return tel


def encode_stamped(fields: tuple[str, ...], step: int, t: float, value: float, run: int | None = None,
                   agent: int = 0, incarnation: int = 0, key: bytes | None = None) -> Float64MultiArray:
    """A plant output or input sample ``[step, t, value]``, its fields named in the layout.

    With ``run``: ``[step, t, value, run, agent, incarnation]`` (the sender's start time, µs),
    and with ``key`` the MAC in ``layout.dim[1].label``.
    """
    values = (float(step), float(t), float(value))
    if run is not None:
        values += (float(run), float(agent), float(incarnation))
        fields = fields + BOUND_FIELDS
    msg = Float64MultiArray(data=array.array("d", values))
    msg.layout.dim = [_layout(fields)]
    return _sign(msg, "plant:" + fields[2], values, key)


def check_stamped(msg: Float64MultiArray, fields: tuple[str, ...], agent: int, run: int,
                  key: bytes | None = None) -> tuple[tuple[float, ...], int | None]:
    """A plant message for ``agent`` in ``run``, checked by :func:`.codec.check_stamped_values`."""
    return check_stamped_values(tuple(float(v) for v in msg.data), _mac_of(msg), fields, agent, run, key)
