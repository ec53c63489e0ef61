"""A worker that fell behind predicts on the freshest position (``service.coalesce_backlog``)."""

from __future__ import annotations

import json
import sqlite3

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from monitor import config as config_mod
from monitor.convert import TelemetryFuser
from monitor.service import Service, Vehicle
from monitor.sim import SimSpec, simulate
from monitor.store import StoreWriter


class _Inbox:
    dropped = 0


class _Bus:
    def __init__(self):
        self.sent = []

    def publish(self, kind, payload, vid):
        self.sent.append((kind, vid, payload))

    def forget(self, vid, kind):
        pass


def _items(seconds: float):
    """What MAVSDK's MavlinkDirect hands the service, for one simulated vehicle."""
    messages, _ = simulate(SimSpec(vehicles=1, seed=2, duration_s=seconds, rate_hz=10.0))
    parser = mavlink2.MAVLink(None)
    out = []
    for t, _sid, data in messages:
        for msg in parser.parse_buffer(data) or []:
            fields = {k: v for k, v in msg.to_dict().items() if k != "mavpackettype"}
            out.append((t, msg.get_srcComponent(), msg.get_type(), json.dumps(fields)))
    return out


@pytest.mark.parametrize("coalesce", [True, False])
def test_a_backlog_is_tracked_and_stored_but_only_its_newest_update_is_predicted(tmp_path, coalesce):
    db = str(tmp_path / "c.db")
    cfg = config_mod.replace(config_mod.load(None), service={"coalesce_backlog": coalesce},
                             database={"path": db})
    service = Service(cfg)
    service.bus = _Bus()
    service.writer = StoreWriter(db, batch_size=50, flush_interval_s=0.05)
    service.writer.start()
    v = Vehicle(1, _Inbox(), TelemetryFuser(1))
    items = _items(12.0)
    half = len(items) // 2
    service._handle(v, items[:half])  # six seconds at once: the worker fell behind
    first_batch = service.updates_in
    for item in items[half:]:  # then one message at a time, as when it keeps up
        service._handle(v, [item])
    service.writer.stop()
    predictions = [p for kind, _, p in service.bus.sent if kind == "prediction"]
    rows = sqlite3.connect(db).execute("SELECT count(*) FROM telemetry").fetchone()[0]
    assert len(predictions) == service.processed
    if coalesce:
        # Of the first batch every update but its newest was coalesced; later none.
        assert first_batch > 40 and service.coalesced == first_batch - 1
        assert v.counts["coalesced"] == service.coalesced
        assert service.processed < service.updates_in - service.coalesced + 1
        # ... and still went into the track and the history.
        assert rows >= service.processed + service.coalesced - 5
    else:
        assert service.coalesced == 0
        assert service.processed >= service.updates_in - 5  # all but the first rows
        assert rows == service.processed
