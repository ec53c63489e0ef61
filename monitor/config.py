"""The service configuration: a typed tree loaded from TOML, validated once at start.

Every section and key is declared here with its default and documented beside it; an
unknown key, a wrong type or a bad value is a ``ConfigError`` naming the file, the key
and the value. ``deploy/uavmon.toml`` is a complete example.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError

DEFAULT_HORIZONS_S = tuple(round(0.5 * k, 1) for k in range(1, 21))  # 0.5 … 10 s


@dataclass(frozen=True)
class ServiceConfig:
    #: Where MAVLink arrives: udpin://HOST:PORT, tcp://HOST:PORT (client) or serial://DEV:BAUD.
    mavlink: tuple[str, ...] = ("udpin://0.0.0.0:14550",)
    #: Passive (default): nothing is ever sent to the vehicles. Active lets MAVSDK talk.
    active: bool = False
    #: A vehicle with no HEARTBEAT and no position for this long is marked lost.
    heartbeat_timeout_s: float = 3.0
    #: When non-empty, only these MAVLink system ids become vehicles.
    allow_system_ids: tuple[int, ...] = ()
    #: Unknown system ids tracked at most (the rest are counted and reported).
    max_vehicles: int = 256
    #: Bound of each per-vehicle queue between MAVSDK's callbacks and the pipeline, in
    #: messages (about 50 a second per vehicle at 10 Hz); when full the oldest is dropped.
    queue_size: int = 64
    #: When a vehicle's inbox holds several position updates at once (the worker fell
    #: behind), all of them go into its track and history but only the newest is
    #: classified, predicted, checked against the fences and published: alerts stay on the
    #: freshest position instead of queueing behind stale ones. Counted as ``coalesced``.
    coalesce_backlog: bool = True
    #: MAVSDK and the link readers run in a child process (``monitor.ingest_process``), so
    #: that their threads never take the interpreter lock from the pipeline.
    ingest_process: bool = True
    #: CPUs for the worker's event loop thread alone (empty: no pinning), and for everything
    #: else of the worker (its other threads, its MAVSDK and history-writer processes; empty:
    #: every CPU not in ``loop_cpus``). A loop that no helper preempts answers sooner.
    loop_cpus: tuple[int, ...] = ()
    helper_cpus: tuple[int, ...] = ()
    #: Seconds between two publications of the status of every vehicle.
    status_interval_s: float = 1.0
    log_level: str = "info"


@dataclass(frozen=True)
class ZenohConfig:
    mode: str = "peer"  # peer | client | router
    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    #: A Zenoh JSON5 config file; mode/listen/connect above are applied on top of it.
    config_file: str = ""
    prefix: str = "uavmon"
    #: Name of this service process in its liveliness token ``{prefix}/worker/{id}``
    #: (empty: ``{hostname}-{pid}``).
    worker_id: str = ""
    #: Multicast scouting finds peers on the LAN; off by default so a sidecar stays local.
    scouting_multicast: bool = False


@dataclass(frozen=True)
class DatabaseConfig:
    path: str = "uavmon.db"
    batch_size: int = 500
    flush_interval_s: float = 0.5
    #: Cap on the database file in MiB (0: none). Past it rows are dropped and counted,
    #: exactly as on a full disk; publishing and alerting go on.
    max_size_mb: float = 0.0


@dataclass(frozen=True)
class PipelineConfig:
    horizons_s: tuple[float, ...] = DEFAULT_HORIZONS_S
    #: Horizons written to the predictions table (the bus carries all of them).
    stored_horizons_s: tuple[float, ...] = (1.0, 3.0, 5.0, 10.0)
    #: Probability the envelope radius is calibrated to contain the true position.
    probability: float = 0.95
    #: The envelope's widening shared by all of a worker's vehicles (``envelope.FleetFactor``).
    fleet_factor: bool = True
    preprocessor: str = "default"
    classifier: str = "dagsvm"
    predictor: str = "default"
    #: Per-plugin options: {plugin name: {option: value}}.
    options: dict[str, dict[str, Any]] = field(default_factory=dict)


@dataclass(frozen=True)
class GeofenceConfig:
    files: tuple[str, ...] = ()
    #: Several inclusion fences: the vehicle must be inside all (PX4) or any (union).
    inclusion_union: bool = False
    #: Fence files for single vehicles: {"system id": [files]}.
    per_vehicle: dict[str, tuple[str, ...]] = field(default_factory=dict)
    #: Global altitude limits in metres AMSL (NaN/absent: none).
    min_alt_m: float = float("nan")
    max_alt_m: float = float("nan")


@dataclass(frozen=True)
class AlertConfig:
    #: Consecutive updates a level must hold before it is raised (M of N below).
    raise_m: int = 2
    raise_n: int = 3
    #: Seconds a level must be absent before it clears (hysteresis).
    clear_after_s: float = 2.0
    #: Extra distance (m) the vehicle must be clear of a fence before an alert clears.
    clear_margin_m: float = 2.0
    #: At most one message per second per (vehicle, fence) unless the level changes.
    min_interval_s: float = 1.0
    sinks: tuple[str, ...] = ("zenoh", "database", "log")


@dataclass(frozen=True)
class Config:
    service: ServiceConfig = field(default_factory=ServiceConfig)
    zenoh: ZenohConfig = field(default_factory=ZenohConfig)
    database: DatabaseConfig = field(default_factory=DatabaseConfig)
    pipeline: PipelineConfig = field(default_factory=PipelineConfig)
    geofence: GeofenceConfig = field(default_factory=GeofenceConfig)
    alerts: AlertConfig = field(default_factory=AlertConfig)


def _coerce(where: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return _build(where, tp, value)
    if origin is tuple:
        (item_tp, _ellipsis) = typing.get_args(tp)
        if isinstance(value, (str, int, float)):
            value = [value]
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return tuple(_coerce(f"{where}[{i}]", item_tp, v) for i, v in enumerate(value))
    if origin is dict:
        key_tp, val_tp = typing.get_args(tp)
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table, got {value!r}")
        return {str(k): _coerce(f"{where}.{k}", val_tp, v) for k, v in value.items()}
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    raise ConfigError(f"{where}: unsupported type {tp}")  # pragma: no cover


def _build(where: str, cls: type, table: dict) -> Any:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ConfigError(f"{where or 'top level'}: unknown key {unknown[0]!r} "
                          f"(known: {', '.join(sorted(names))})")
    kwargs = {k: _coerce(f"{where}.{k}" if where else k, hints[k], v) for k, v in table.items()}
    return cls(**kwargs)


def validate(cfg: Config, where: str = "config") -> Config:
    """Value checks that types alone do not catch."""
    if cfg.zenoh.mode not in ("peer", "client", "router"):
        raise ConfigError(f"{where}: zenoh.mode must be peer, client or router, got {cfg.zenoh.mode!r}")
    if not 0.5 <= cfg.pipeline.probability < 1.0:
        raise ConfigError(f"{where}: pipeline.probability must be in [0.5, 1), got {cfg.pipeline.probability}")
    hs = cfg.pipeline.horizons_s
    if not hs or any(h <= 0 or h > 60 for h in hs) or list(hs) != sorted(set(hs)):
        raise ConfigError(f"{where}: pipeline.horizons_s must be increasing, in (0, 60] s, got {list(hs)}")
    missing = [h for h in cfg.pipeline.stored_horizons_s if h not in hs]
    if missing:
        raise ConfigError(f"{where}: pipeline.stored_horizons_s {missing} not in pipeline.horizons_s")
    if cfg.service.heartbeat_timeout_s <= 0:
        raise ConfigError(f"{where}: service.heartbeat_timeout_s must be positive")
    if cfg.service.queue_size < 1 or cfg.database.batch_size < 1:
        raise ConfigError(f"{where}: service.queue_size and database.batch_size must be >= 1")
    for sid in cfg.service.allow_system_ids:
        if not 1 <= sid <= 255:
            raise ConfigError(f"{where}: service.allow_system_ids: {sid} is not a MAVLink system id (1-255)")
    usable = os.sched_getaffinity(0)
    for key in ("loop_cpus", "helper_cpus"):
        bad = sorted(set(getattr(cfg.service, key)) - usable)
        if bad:
            raise ConfigError(f"{where}: service.{key}: CPU {bad[0]} is not one this process may use "
                              f"({', '.join(map(str, sorted(usable)))})")
    if cfg.service.helper_cpus and not cfg.service.loop_cpus:
        raise ConfigError(f"{where}: service.helper_cpus needs service.loop_cpus")
    if cfg.alerts.raise_m < 1 or cfg.alerts.raise_n < cfg.alerts.raise_m:
        raise ConfigError(f"{where}: alerts.raise_m/raise_n must satisfy 1 <= M <= N")
    return cfg


def check_path(where: str, path: str, must_exist: bool = True) -> Path:
    """A path named by a config: no NUL bytes, expanded, and (optionally) a readable file."""
    if "\0" in path:
        raise ConfigError(f"{where}: path contains a NUL byte")
    p = Path(os.path.expanduser(path))
    if must_exist and not p.is_file():
        raise ConfigError(f"{where}: no such file: {path}")
    return p


def load(path: str | None = None) -> Config:
    """The config of ``path`` (TOML) over the defaults, or the defaults alone."""
    if path is None:
        return validate(Config(), "defaults")
    p = check_path("--config", path)
    try:
        table = tomllib.loads(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"{path}: cannot read: {e}") from e
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from e
    try:
        cfg = _build("", Config, table)
    except ConfigError as e:
        raise ConfigError(f"{path}: {e}") from None
    return validate(cfg, path)


def replace(cfg: Config, **sections: dict[str, Any]) -> Config:
    """A copy of ``cfg`` with keys of some sections overridden (CLI flags)."""
    changes = {}
    for name, overrides in sections.items():
        overrides = {k: v for k, v in overrides.items() if v is not None}
        if overrides:
            changes[name] = dataclasses.replace(getattr(cfg, name), **overrides)
    return validate(dataclasses.replace(cfg, **changes), "command line")

