"""The MAVLink fleet simulator (``uavmon sim``).

In: a ``SimSpec`` (vehicles, seed, duration, rates, types, sensor switches, scenario,
faults). Out: MAVLink 2 messages of every vehicle in time order (``simulate``), written
as a ``.tlog`` with a truth sidecar (``write_tlog`` / ``read_truth``) or sent over UDP
(``send_udp``). Modules, in the order a flight is made: ``spec`` (what is asked, the
parameter ranges and their train/test split), ``mission`` (random missions and geofence
scenarios), ``waypoints`` (guidance-law flights chasing random waypoints, the ``waypoints``
scenario), ``kinematics`` (the true path and attitude), ``sensors`` (noise, glitches,
losses), ``mavlink_out`` (framing), ``truth`` (sidecar), ``fleet`` (putting it together)
and ``cli``.
"""

from .fleet import VehicleRun, send_udp, simulate, simulate_vehicle, write_tlog, write_tlog_stats
from .spec import (DEFAULT_ZONE, SCENARIOS, SETTLE_S, VEHICLE_TYPES, SensorSpec, SimSpec,
                   VehicleParams, validate)
from .truth import CSV_COLUMNS, TruthTrack, read_truth

__all__ = [
    "CSV_COLUMNS", "DEFAULT_ZONE", "SCENARIOS", "SETTLE_S", "VEHICLE_TYPES", "SensorSpec",
    "SimSpec", "TruthTrack", "VehicleParams", "VehicleRun", "read_truth", "send_udp",
    "simulate", "simulate_vehicle", "validate", "write_tlog", "write_tlog_stats",
]
