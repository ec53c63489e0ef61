"""The project's own messages: frozen dataclasses with SI units in the field names.

Everything downstream of the adapters speaks these types; ``to_wire`` / ``from_wire`` are
the one place they become JSON. On the wire every payload carries ``schema_version``,
``vehicle_id`` and ``t`` (UNIX seconds of the telemetry sample the message is about), and
NaN (a field the vehicle did not send) becomes ``null``.
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any

import orjson

SCHEMA_VERSION = 1

#: The five flight states of the seed paper (§III-C), in its order A–E.
FLIGHT_STATES: tuple[str, ...] = ("climb", "level", "circle", "turn", "descent")

ALERT_LEVELS: tuple[str, ...] = ("advisory", "warning", "breach")

NAN = float("nan")


@dataclass(frozen=True, slots=True)
class TelemetrySample:
    """One position update of one vehicle, with the latest attitude, pressure and IMU.

    ``t_s`` is UNIX seconds of when the position was measured (live: when it was
    received; replay: the vehicle clock placed on the log's record times). Fields a
    vehicle did not send are NaN.
    """

    vehicle_id: int
    t_s: float
    lat_deg: float
    lon_deg: float
    alt_m: float  # AMSL
    vn_m_s: float = NAN
    ve_m_s: float = NAN
    vd_m_s: float = NAN
    roll_rad: float = NAN
    pitch_rad: float = NAN
    yaw_rad: float = NAN
    press_hpa: float = NAN
    gyro_x_rad_s: float = NAN
    gyro_y_rad_s: float = NAN
    gyro_z_rad_s: float = NAN
    acc_x_m_s2: float = NAN
    acc_y_m_s2: float = NAN
    acc_z_m_s2: float = NAN
    time_boot_s: float = NAN  # the vehicle's own clock, when it sent one
    received_t_s: float = NAN  # monotonic-free wall time the sample reached us (latency)


@dataclass(frozen=True, slots=True)
class StateEstimate:
    """The recognised flight state of one vehicle at ``t_s``."""

    vehicle_id: int
    t_s: float
    state: str  # one of FLIGHT_STATES
    confidence: float  # 0..1


@dataclass(frozen=True, slots=True)
class Prediction:
    """Predicted positions at ``t_s + horizons_s`` made from samples up to ``t_s``.

    ``circles`` are the envelope circles of paper §IV-B.2: each lies in the plane
    orthogonal to the direction of travel (``normals_enu``, local east-north-up unit
    vectors) around the predicted point, with ``radii_m`` chosen so that the true
    position falls inside the sphere of that radius with the configured probability.
    """

    vehicle_id: int
    t_s: float
    model: str
    state: str
    horizons_s: tuple[float, ...]
    lat_deg: tuple[float, ...]
    lon_deg: tuple[float, ...]
    alt_m: tuple[float, ...]
    radii_m: tuple[float, ...]
    normals_enu: tuple[tuple[float, float, float], ...] = ()
    probability: float = 0.95


@dataclass(frozen=True, slots=True)
class Alert:
    """A geofence alert of one (vehicle, fence) pair.

    ``breach_count`` and ``breach_type`` follow MAVLink's FENCE_STATUS (FENCE_BREACH:
    0 none, 1 minimum altitude, 2 maximum altitude, 3 boundary).
    """

    id: str
    vehicle_id: int
    t_s: float
    level: str  # advisory | warning | breach | clear
    fence: str
    time_to_breach_s: float
    distance_m: float
    lat_deg: float
    lon_deg: float
    alt_m: float
    message: str
    breach_count: int = 0
    breach_type: int = 0
    cleared_t_s: float = NAN


@dataclass(frozen=True, slots=True)
class VehicleStatus:
    """Liveness of one vehicle as the service sees it, with its drop counters."""

    vehicle_id: int
    t_s: float
    status: str  # online | lost
    flight_id: int = 0
    counters: dict[str, int] = field(default_factory=dict)


_WIRE_TYPES = {
    "telemetry": TelemetrySample,
    "state": StateEstimate,
    "prediction": Prediction,
    "alert": Alert,
    "status": VehicleStatus,
}


def _clean(value: Any) -> Any:
    if isinstance(value, float):
        return None if not math.isfinite(value) else value
    if isinstance(value, (tuple, list)):
        try:
            if math.isfinite(sum(value)):  # all numbers and all finite (a path): as they are
                return list(value)
        except (TypeError, ValueError, OverflowError):  # strings, nested tuples, huge ints
            pass
        if value and isinstance(value[0], (tuple, list)):
            try:
                if math.isfinite(sum(map(sum, value))):  # rows of finite numbers (normals)
                    return [list(v) for v in value]
            except (TypeError, ValueError, OverflowError):
                pass
        return [_clean(v) for v in value]
    if isinstance(value, dict):
        return {k: _clean(v) for k, v in value.items()}
    return value


#: (attribute, wire key) of each message class, computed once per class.
_WIRE_NAMES: dict[type, tuple[tuple[str, str], ...]] = {}


def _wire_names(cls: type) -> tuple[tuple[str, str], ...]:
    names = _WIRE_NAMES.get(cls)
    if names is None:
        names = tuple((f.name, "t" if f.name == "t_s" else f.name) for f in dataclasses.fields(cls))
        _WIRE_NAMES[cls] = names
    return names


def to_wire(message: Any) -> dict[str, Any]:
    """The JSON-ready dict of a message: ``t_s`` becomes ``t``, NaN becomes null."""
    out: dict[str, Any] = {"schema_version": SCHEMA_VERSION}
    for attr, key in _wire_names(message.__class__):
        value = getattr(message, attr)
        cls = value.__class__
        if cls is float:
            out[key] = value if value - value == 0.0 else None
        elif cls is int or cls is str:
            out[key] = value
        else:
            out[key] = _clean(value)
    return out


def encode(message: Any) -> bytes:
    """UTF-8 JSON of ``to_wire(message)`` (compact; orjson, five times faster than the standard
    library on a prediction, the same values: 58 → 12 µs). orjson itself writes NaN and
    infinities as null, at any depth, so the fields go to it as they are (a prediction 13 →
    5 µs); ``to_wire`` is the path for what it refuses."""
    out: dict[str, Any] = {"schema_version": SCHEMA_VERSION}
    for attr, key in _wire_names(message.__class__):
        out[key] = getattr(message, attr)
    try:
        return orjson.dumps(out)
    except TypeError:
        return orjson.dumps(to_wire(message))


def from_wire(kind: str, payload: dict[str, Any]) -> Any:
    """Rebuild a message of ``kind`` (a key suffix: telemetry, state, ...) from its dict."""
    cls = _WIRE_TYPES[kind]
    kwargs = {}
    for f in dataclasses.fields(cls):
        key = "t" if f.name == "t_s" else f.name
        if key not in payload:
            continue
        value = payload[key]
        if value is None:
            value = NAN
        elif f.name == "normals_enu":
            value = tuple(tuple(v) for v in value)
        elif isinstance(value, list):
            value = tuple(NAN if v is None else v for v in value)
        kwargs[f.name] = value
    return cls(**kwargs)


def decode(kind: str, data: bytes) -> Any:
    return from_wire(kind, json.loads(data))
