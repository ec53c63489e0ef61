"""``uavmon run``: the asyncio service around the numeric core.

In: MAVLink through ``monitor.ingest`` (one MAVSDK instance, one ``Inbox`` per system), run
in a child process by ``monitor.ingest_process`` unless ``service.ingest_process`` is off.
Out: the accepted updates on the Zenoh bus (``monitor.bus``), in the history database
(``monitor.store.StoreWriter``, the batching writer process) and, for alerts, through
the configured sink plugins.

One asyncio task takes the items of every vehicle whose inbox has some, in batches of up
to ``BATCH_VEHICLES`` vehicles: it converts them at the boundary (``monitor.convert``),
runs the vehicles' pipelines stage by stage across the batch (``pipeline.process_batch``;
when a vehicle's items hold several position updates, only the newest is predicted:
``service.coalesce_backlog``), then publishes and stores the results; a watchdog
marks vehicles lost after ``service.heartbeat_timeout_s`` without a heartbeat or a position, publishes their
status and forgets their stale prediction. A vehicle that comes back continues the same
flight record (its track window restarts after the gap). SIGTERM / SIGINT flush the
database and exit.
"""

from __future__ import annotations

import asyncio
import collections
import concurrent.futures
import gc
import itertools
import json
import logging
import os
import signal
import threading
import time
from dataclasses import dataclass, field

import orjson

from . import registry
from .bus import Bus
from .config import Config
from .convert import RAW_GPS_FALLBACK_S, TelemetryFuser
from .errors import MonitorError, TelemetryRejected
from .ingest import Inbox, MavlinkIngest
from .ingest_process import IngestProcess
from .latency import LatencyHistogram
from .messages import VehicleStatus, encode
from .pipeline import StepResult, VehiclePipeline, fleet_factor, process_batch, warm_up
from .protocols import SinkContext
from .store import StoreWriter

log = logging.getLogger("uavmon.service")

MAV_TYPE_GCS = 6
MAV_AUTOPILOT_INVALID = 8
#: Component ids of autopilots (MAV_COMP_ID_AUTOPILOT1); radios, gimbals, cameras are not vehicles.
AUTOPILOT_COMPONENTS = frozenset({1})
#: Vehicles handled in one batch before the loop reads its links again (``_runner``).
BATCH_VEHICLES = 32


class _AlertStore:
    """What the database sink sees as ``context.store``: the writer, with flight ids."""

    def __init__(self, writer: StoreWriter, flights: dict[int, int]):
        self._writer, self._flights = writer, flights

    def add_alert(self, alert, flight_id=None) -> None:
        self._writer.call("add_alert", alert, flight_id or self._flights.get(alert.vehicle_id))


@dataclass
class Vehicle:
    system_id: int
    inbox: Inbox | None
    fuser: TelemetryFuser
    pipeline: VehiclePipeline | None = None
    #: The flight's id, or until the writer has opened it the Future of that id (the
    #: writer resolves it itself, so the event loop never waits for the database).
    flight_id: int | concurrent.futures.Future | None = None
    is_vehicle: bool | None = None  # None until its autopilot's HEARTBEAT arrives
    online: bool = False
    last_seen_s: float = 0.0
    discovered_s: float = 0.0  # when its autopilot's HEARTBEAT made it a vehicle
    counts: collections.Counter = field(default_factory=collections.Counter)


def _flight_number(flight_id) -> int:
    """The flight id for a status message (0 while the writer has not opened it yet)."""
    if isinstance(flight_id, concurrent.futures.Future):
        return flight_id.result() if flight_id.done() and flight_id.exception() is None else 0
    return flight_id or 0


class Service:
    def __init__(self, cfg: Config, fences: list | None = None,
                 fences_per_vehicle: dict[int, list] | None = None):
        self.cfg = cfg
        self.fences = list(fences or [])
        self.fences_per_vehicle = fences_per_vehicle or {}
        self.fleet = fleet_factor(cfg)
        self.vehicles: dict[int, Vehicle] = {}
        self.flights: dict[int, int] = {}
        self.latency = LatencyHistogram()  # receipt to publish, of every update published
        self.updates_in = 0  # position updates that reached a pipeline
        self.processed = 0  # updates published (the rest were rejected by preprocessing)
        self.coalesced = 0  # backlogged updates tracked and stored, not predicted
        self.started = asyncio.Event()
        self._stop = asyncio.Event()
        # Fail on a bad plugin name or link now, with one line, rather than at the first vehicle.
        for group, name in (("uavmon.classifiers", cfg.pipeline.classifier),
                            ("uavmon.predictors", cfg.pipeline.predictor)):
            registry.load(group, name)
        self._cpus = os.sched_getaffinity(0)  # before any pinning (``_pin``)
        self.ingest = (IngestProcess if cfg.service.ingest_process else MavlinkIngest)(
            cfg.service, self._on_system)
        self.bus = None
        self.writer = None
        self._ready: dict[int, Vehicle] = {}  # vehicles with items to handle, oldest first
        self._wake = asyncio.Event()
        self._runner_task: asyncio.Task | None = None

    def stop(self) -> None:
        self._stop.set()

    # ---- start-up and shutdown -------------------------------------------------------
    async def run(self) -> None:
        loop = asyncio.get_running_loop()
        self._loop = loop
        # First: a stop asked for while starting ends the start-up, through the shutdown.
        for sig in (signal.SIGTERM, signal.SIGINT):
            try:
                loop.add_signal_handler(sig, self._stop.set)
            except (NotImplementedError, RuntimeError):  # not the main thread
                pass
        log.info("preparing the numeric core (the first run after an install compiles it, about 25 s)")
        took = warm_up(self.cfg)  # before any vehicle's update waits on a compiler
        log.info("numeric core ready in %.1f s", took)
        try:
            self.bus = Bus(self.cfg.zenoh, self.cfg.zenoh.worker_id or None)
            if self.cfg.database.path:
                db = self.cfg.database
                self.writer = StoreWriter(db.path, db.batch_size, db.flush_interval_s,
                                          max_size_mb=db.max_size_mb)
                self.writer.start()
            context = SinkContext(publish=self.bus.publish,
                                  store=_AlertStore(self.writer, self.flights) if self.writer else None,
                                  logger=logging.getLogger("uavmon.alerts"))
            self.sinks = [registry.load("uavmon.sinks", name)(context) for name in self.cfg.alerts.sinks]
            self._runner_task = asyncio.create_task(self._runner(), name="vehicles")
            await self.ingest.start()
            self._pin()
            watchdog = asyncio.create_task(self._watchdog())
            # What lives as long as the service (modules, models, sessions) goes to the
            # permanent generation, where the collector never walks it: a full collection
            # stalled every vehicle's updates for 50-80 ms (the p99 at ten vehicles).
            gc.collect()
            gc.freeze()
            self.started.set()
            log.info("uavmon running: mavlink %s, zenoh %s %s, db %s", list(self.cfg.service.mavlink),
                     self.cfg.zenoh.mode, list(self.cfg.zenoh.listen) or list(self.cfg.zenoh.connect),
                     self.cfg.database.path or "(none)")
            await self._stop.wait()
            watchdog.cancel()
        finally:
            await self._shutdown()

    async def _shutdown(self) -> None:
        if self._runner_task is not None:  # first, so that nothing competes with the flush
            self._runner_task.cancel()
        await self.ingest.stop()
        now = time.time()
        for v in self.vehicles.values():
            if v.flight_id is not None and self.writer:
                self.writer.call("set_summary", v.flight_id, self._summary(v))
                self.writer.call("end_flight", v.flight_id, v.last_seen_s or now)
        if self.writer:
            await asyncio.to_thread(self.writer.stop, 4.0)
        if self.bus is not None:
            self.bus.close()
        log.info("uavmon stopped: %d updates processed", self.processed)

    # ---- vehicles --------------------------------------------------------------------
    def _on_system(self, system_id: int, has_autopilot: bool = False) -> Inbox | None:
        if system_id in self.vehicles:
            return self.vehicles[system_id].inbox
        v = Vehicle(system_id, None, TelemetryFuser(system_id))
        v.inbox = Inbox(self._loop, self.cfg.service.queue_size, lambda _inbox, v=v: self._mark_ready(v))
        self.vehicles[system_id] = v
        if has_autopilot:
            self._become_vehicle(v, time.time())
        return v.inbox

    def _become_vehicle(self, v: Vehicle, t_s: float) -> None:
        v.is_vehicle = True
        v.discovered_s = t_s
        fences = self.fences + self.fences_per_vehicle.get(v.system_id, [])
        v.pipeline = VehiclePipeline(v.system_id, self.cfg, fences, fleet=self.fleet)
        gc.freeze()  # its models and buffers live as long as the vehicle: see run()
        if self.writer:
            v.flight_id = self.writer.open_flight(v.system_id, "live", t_s)
            self.flights[v.system_id] = v.flight_id
        log.info("vehicle %d discovered", v.system_id)

    # ---- the vehicles' updates, in batches -------------------------------------------
    def _mark_ready(self, v: Vehicle) -> None:
        self._ready[v.system_id] = v
        if not self._wake.is_set():
            self._wake.set()

    async def _runner(self) -> None:
        """Handle every vehicle whose inbox has items, at most ``BATCH_VEHICLES`` at a time,
        then let the loop read its links again."""
        ready = self._ready
        while True:
            await self._wake.wait()
            self._wake.clear()
            while ready:
                batch = []
                for sid in list(itertools.islice(ready, BATCH_VEHICLES)):
                    v = ready.pop(sid)
                    batch.append((v, v.inbox.take()))
                try:
                    self._handle_batch(batch)
                except Exception:  # each vehicle's faults are caught inside: this is a bug
                    log.exception("a batch of %d vehicles failed", len(batch))
                await asyncio.sleep(0)

    def _handle(self, v: Vehicle, items: list) -> None:
        """One vehicle's items (``_handle_batch`` of one)."""
        self._handle_batch([(v, items)])

    def _handle_batch(self, batch: list[tuple[Vehicle, list]]) -> None:
        """Convert each vehicle's items, run the pipelines stage by stage across the batch
        (``pipeline.process_batch``), then publish every result: the numeric core runs
        back to back, its code and models still in the CPU's caches, rather than
        interleaved with Zenoh, the writer and the loop."""
        pending = []  # (vehicle, its samples to predict, oldest first)
        for v, items in batch:
            samples = self._guarded(v, self._samples, v, items)
            if samples:
                samples = self._guarded(v, self._backlog, v, samples)
            if samples:
                pending.append((v, samples))
        # A vehicle's k-th update goes in the k-th call: it needs the ones before it.
        for k in range(max((len(samples) for _, samples in pending), default=0)):
            updates = [(v, samples[k]) for v, samples in pending if k < len(samples)]
            results = process_batch([(v.pipeline, sample) for v, (sample, _) in updates])
            for (v, (_, t_s)), r in zip(updates, results):
                if isinstance(r, Exception):
                    self._error(v, r)
                elif r is not None:
                    self._guarded(v, self._publish, v, r, t_s)

    def _guarded(self, v: Vehicle, fn, *args):
        try:
            return fn(*args)
        except Exception as e:  # noqa: BLE001 - never let one vehicle's data stop the others
            self._error(v, e)
        return None

    def _error(self, v: Vehicle, e: Exception) -> None:
        v.counts["error"] += 1
        if isinstance(e, MonitorError):
            log.warning("vehicle %d: %s", v.system_id, e)
        else:
            log.error("vehicle %d: unexpected error", v.system_id, exc_info=e)

    def _samples(self, v: Vehicle, items: list) -> list:
        """The position updates in ``items``: (sample, received t), oldest first."""
        samples: list = []
        for t_s, component_id, name, fields_json in items:
            if component_id not in AUTOPILOT_COMPONENTS:
                v.counts["non_autopilot_component"] += 1
                continue
            try:
                fields = orjson.loads(fields_json)
            except orjson.JSONDecodeError:
                try:  # NaN or Infinity literals, numbers beyond a double
                    fields = json.loads(fields_json)
                except ValueError:
                    v.counts["bad_json"] += 1
                    continue
            if name == "HEARTBEAT":
                if fields.get("autopilot") == MAV_AUTOPILOT_INVALID or fields.get("type") == MAV_TYPE_GCS:
                    if v.is_vehicle is None:
                        v.is_vehicle = False
                    continue
                if not v.is_vehicle:
                    self._become_vehicle(v, t_s)
                self._seen(v, t_s)
                continue
            if not v.is_vehicle:
                v.counts["before_heartbeat"] += 1
                continue
            try:
                sample = v.fuser.update(name, fields, t_s)
            except TelemetryRejected as e:
                v.counts[e.reason] += 1
                continue
            if sample is None:
                continue
            self._seen(v, t_s)
            self.updates_in += 1
            samples.append((sample, t_s))
        return samples

    def _backlog(self, v: Vehicle, samples: list) -> list:
        """With ``service.coalesce_backlog``, all but the newest sample only into the track
        and the history; returns the samples left to predict."""
        if not self.cfg.service.coalesce_backlog:
            return samples
        for sample, _ in samples[:-1]:
            clean = v.pipeline.ingest(sample)
            v.counts["coalesced"] += 1
            self.coalesced += 1
            if clean is not None and self.writer and v.flight_id is not None:
                self.writer.call("add_telemetry", v.flight_id, clean)
        return samples[-1:]

    def _seen(self, v: Vehicle, t_s: float) -> None:
        v.last_seen_s = t_s
        if not v.online:
            v.online = True
            self._publish_status(v)

    def _publish(self, v: Vehicle, r: StepResult, received_t_s: float) -> None:
        bus, vid = self.bus, v.system_id
        bus.publish("telemetry", encode(r.clean), vid)
        bus.publish("state", encode(r.state), vid)
        if r.prediction is not None:
            bus.publish("prediction", encode(r.prediction), vid)
        for alert in r.alerts:
            for sink in self.sinks:
                sink.emit(alert)
        self.latency.add(time.time() - received_t_s)
        self.processed += 1
        if self.writer and v.flight_id is not None:
            # One queued call per update (telemetry, state and prediction rows together).
            self.writer.add_update(v.flight_id, r.clean, r.state, r.prediction,
                                   self.cfg.pipeline.stored_horizons_s)

    def _pin(self) -> None:
        """``service.loop_cpus``: this thread (the event loop) there, and every other thread
        of this process and of its children on ``service.helper_cpus``."""
        loop_cpus = set(self.cfg.service.loop_cpus)
        if not loop_cpus:
            return
        helpers = set(self.cfg.service.helper_cpus) or (self._cpus - loop_cpus) or loop_cpus
        me = threading.get_native_id()
        for pid in (os.getpid(), self.ingest.pid, self.writer.pid if self.writer else None):
            if pid is None:
                continue
            try:
                tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
            except OSError:  # ended meanwhile
                continue
            for tid in tids:
                try:
                    os.sched_setaffinity(tid, loop_cpus if tid == me else helpers)
                except OSError:
                    pass

    # ---- liveness --------------------------------------------------------------------
    def _summary(self, v: Vehicle) -> dict[str, int]:
        out = dict(v.counts)
        for k, n in v.fuser.counts.items():
            out[k] = out.get(k, 0) + n
        if v.pipeline is not None:
            for k, n in v.pipeline.summary.items():
                out[k] = out.get(k, 0) + n
        out["inbox_dropped"] = v.inbox.dropped + self.ingest.dropped(v.system_id)
        return out

    def _publish_status(self, v: Vehicle) -> None:
        status = VehicleStatus(v.system_id, time.time(), "online" if v.online else "lost",
                               _flight_number(v.flight_id), self._summary(v))
        self.bus.publish("status", encode(status), v.system_id)

    async def _watchdog(self) -> None:
        timeout = self.cfg.service.heartbeat_timeout_s
        interval = min(self.cfg.service.status_interval_s, timeout / 4)
        last_status = 0.0
        while True:
            await asyncio.sleep(interval)
            now = time.time()
            periodic = now - last_status >= self.cfg.service.status_interval_s
            if periodic:
                last_status = now
                self._pin()  # threads and processes started since (a restarted MAVSDK process)
            for v in list(self.vehicles.values()):
                if not v.is_vehicle or not v.last_seen_s:
                    continue  # discovered, nothing handled yet: neither online nor lost
                # subscribe_local is True only the first time (the ingest keeps the taps).
                if (now - v.discovered_s > RAW_GPS_FALLBACK_S and now - v.fuser.last_global_t_s > RAW_GPS_FALLBACK_S
                        and v.fuser.local_position_usable() and self.ingest.subscribe_local(v.system_id)):
                    log.info("vehicle %d sends no global position: reading its LOCAL_POSITION_NED too",
                             v.system_id)
                # Liveness from the inbox too: a busy pipeline must not make a vehicle "lost".
                seen = max(v.last_seen_s, v.inbox.last_offer_s)
                if v.online and now - seen > timeout:
                    v.online = False
                    self.bus.forget(v.system_id, "prediction")
                    log.warning("vehicle %d lost (silent for %.1f s)", v.system_id, now - seen)
                    self._publish_status(v)
                    if self.writer and v.flight_id is not None:
                        self.writer.call("end_flight", v.flight_id, v.last_seen_s)
                        self.writer.call("set_summary", v.flight_id, self._summary(v))
                elif periodic:
                    self._publish_status(v)

    def report(self) -> dict:
        return {
            "vehicles": sorted(k for k, v in self.vehicles.items() if v.is_vehicle),
            "updates_in": self.updates_in,
            "processed": self.processed,
            "coalesced": self.coalesced,
            "latency_p50_ms": 1e3 * self.latency.quantile_s(0.5),
            "latency_p99_ms": 1e3 * self.latency.quantile_s(0.99),
            "latency_histogram": self.latency.counts,
            "ingest": self.ingest.report(),
            "bus": self.bus.report() if self.bus is not None else {},
            "per_vehicle": {k: self._summary(v) for k, v in self.vehicles.items()},
            "store": {"dropped": getattr(self.writer, "dropped", 0),
                      "errors": getattr(self.writer, "errors", 0)} if self.writer else {},
            "gc": {"frozen_objects": gc.get_freeze_count(),
                   "full_collections": gc.get_stats()[2]["collections"]},
            "fleet_factor": self.fleet.report() if self.fleet is not None else {},
        }
