"""Many vehicles' updates handled together (``pipeline.process_batch``, ``Service._handle_batch``)."""

from __future__ import annotations

import asyncio
import json
import threading

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from monitor import config as config_mod
from monitor.convert import TelemetryFuser, samples_from_mavlink
from monitor.errors import MonitorError
from monitor.ingest import Inbox
from monitor.messages import encode
from monitor.pipeline import VehiclePipeline, process_batch
from monitor.service import Service, Vehicle
from monitor.sim import SimSpec, simulate

CFG = config_mod.load(None)


@pytest.fixture(scope="module")
def flight():
    messages, _ = simulate(SimSpec(vehicles=3, seed=5, duration_s=30.0, rate_hz=10.0))
    return list(messages)


def _encoded(result) -> bytes:
    return encode(result.state) + encode(result.prediction) + encode(result.clean)


def test_process_batch_gives_what_process_gives_one_vehicle_at_a_time(flight):
    samples = sorted(samples_from_mavlink(flight), key=lambda s: s.t_s)
    alone = {vid: VehiclePipeline(vid, CFG) for vid in (1, 2, 3)}
    together = {vid: VehiclePipeline(vid, CFG) for vid in (1, 2, 3)}
    expected, got = [], []
    for s in samples:
        r = alone[s.vehicle_id].process(s)
        if r is not None:
            expected.append(_encoded(r))
    i = 0
    while i < len(samples):
        batch, seen = [], set()
        while i < len(samples) and samples[i].vehicle_id not in seen:
            seen.add(samples[i].vehicle_id)
            batch.append((together[samples[i].vehicle_id], samples[i]))
            i += 1
        got += [_encoded(r) for r in process_batch(batch) if r is not None]
    assert len(expected) > 500 and got == expected


class _Boom(MonitorError):
    pass


def test_a_failing_stage_stops_only_its_own_vehicle(flight):
    samples = sorted(samples_from_mavlink(flight), key=lambda s: s.t_s)
    pipes = {vid: VehiclePipeline(vid, CFG) for vid in (1, 2, 3)}
    for s in samples[: len(samples) // 2]:
        pipes[s.vehicle_id].process(s)

    def broken(track):
        raise ZeroDivisionError("a classifier bug")

    def refusing(track, state, horizons):
        raise _Boom("refused")

    pipes[1].classifier.classify = broken
    pipes[2].predictor.predict = refusing
    rest = samples[len(samples) // 2:]
    nxt = {vid: next(s for s in rest if s.vehicle_id == vid) for vid in (1, 2, 3)}
    out = process_batch([(pipes[vid], nxt[vid]) for vid in (1, 2, 3)])
    assert out[0] is None and pipes[1].counts["stage_error:ZeroDivisionError"] == 1
    assert len(pipes[1].track) == 0  # its window restarts
    assert isinstance(out[1], _Boom)
    assert out[2] is not None and out[2].prediction is not None


def test_process_batch_refuses_two_updates_of_one_pipeline(flight):
    samples = [s for s in samples_from_mavlink(flight) if s.vehicle_id == 1]
    pipe = VehiclePipeline(1, CFG)
    with pytest.raises(ValueError, match="one update per pipeline"):
        process_batch([(pipe, samples[0]), (pipe, samples[1])])


class _Bus:
    def __init__(self):
        self.sent = []

    def publish(self, kind, payload, vid):
        self.sent.append((kind, vid, payload))


def _items(flight, vid):
    """What MAVSDK's MavlinkDirect hands the service for vehicle ``vid``."""
    parser = mavlink2.MAVLink(None)
    out = []
    for t, sid, data in flight:
        if sid != vid:
            continue
        for msg in parser.parse_buffer(data) or []:
            fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
            out.append((t, msg.get_srcComponent(), msg.get_type(), json.dumps(fields)))
    return out


def _service(coalesce: bool) -> Service:
    cfg = config_mod.replace(CFG, service={"coalesce_backlog": coalesce}, database={"path": ""})
    service = Service(cfg)
    service.bus = _Bus()
    service.sinks = []
    return service


@pytest.mark.parametrize("coalesce", [True, False])
def test_a_batch_of_vehicles_publishes_what_each_vehicle_alone_does(flight, coalesce):
    items = {vid: _items(flight, vid) for vid in (1, 2, 3)}
    alone, together = _service(coalesce), _service(coalesce)
    va = {vid: Vehicle(vid, Inbox(None, 10), TelemetryFuser(vid)) for vid in items}
    vt = {vid: Vehicle(vid, Inbox(None, 10), TelemetryFuser(vid)) for vid in items}
    step = 13  # messages per vehicle per hand-over: two or three updates each
    for k in range(0, max(map(len, items.values())), step):
        for vid in items:
            alone._handle(va[vid], items[vid][k:k + step])
        together._handle_batch([(vt[vid], items[vid][k:k + step]) for vid in items])
    def by_vehicle(service):
        return {vid: [p for kind, v, p in service.bus.sent if v == vid and kind == "prediction"] for vid in items}
    assert by_vehicle(together) == by_vehicle(alone)
    assert all(len(p) > 50 for p in by_vehicle(alone).values())
    assert together.coalesced == alone.coalesced and (together.coalesced > 0) == coalesce


def test_garbage_from_one_vehicle_leaves_the_others_in_its_batch(flight):
    service = _service(True)
    good = Vehicle(2, Inbox(None, 10), TelemetryFuser(2))
    bad = Vehicle(1, Inbox(None, 10), TelemetryFuser(1))
    items = _items(flight, 2)
    bad_items = [(t, 1, name, "{not json") for t, _, name, _ in _items(flight, 1)[:50]]
    bad_items.append((0.0, 1, "HEARTBEAT", None))  # not even bytes: an error, counted
    service._handle_batch([(bad, bad_items), (good, items)])
    assert bad.counts["bad_json"] == 50 and bad.counts["error"] == 1
    assert any(kind == "prediction" and vid == 2 for kind, vid, _ in service.bus.sent)


def test_an_inbox_tells_its_consumer_once_until_it_is_taken():
    async def scenario():
        told = []
        inbox = Inbox(asyncio.get_running_loop(), 4, told.append)
        for i in range(6):
            inbox.offer((float(i), 1, "ATTITUDE", "{}"), in_loop=True)
        assert told == [inbox] and inbox.dropped == 2
        assert [it[0] for it in inbox.take()] == [2.0, 3.0, 4.0, 5.0]
        threading.Thread(target=inbox.offer, args=((6.0, 1, "ATTITUDE", "{}"),)).start()
        for _ in range(100):
            if len(told) == 2:
                break
            await asyncio.sleep(0.01)
        assert told == [inbox, inbox] and [it[0] for it in inbox.take()] == [6.0]
        assert inbox.take() == []

    asyncio.run(scenario())
