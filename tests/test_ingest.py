"""The MAVSDK adapter with the real MAVSDK: passive sockets, allow-list, id bounds, conflicts."""

from __future__ import annotations

import asyncio
import json
import socket
import threading
import time

import pytest
from pymavlink.dialects.v20 import common as mavlink2

from monitor.config import ServiceConfig
from monitor.ingest import HELD_FRAMES, Inbox, Link, MavlinkIngest

pytestmark = pytest.mark.integration


class _Buf:
    def __init__(self):
        self.data = b""

    def write(self, b):
        self.data += b

    def take(self) -> bytes:
        d, self.data = self.data, b""
        return d


def vehicle(sysid: int, comp: int = 1):
    buf = _Buf()
    return buf, mavlink2.MAVLink(buf, srcSystem=sysid, srcComponent=comp)


def burst(sysid: int, k: int, comp: int = 1) -> bytes:
    buf, mav = vehicle(sysid, comp)
    mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4)
    mav.global_position_int_send(k * 100, 473977420 + k, 85455940, 500000, 12000, 100, 0, 0, 9000)
    return buf.take()


async def _run(cfg: ServiceConfig, feed):
    loop = asyncio.get_running_loop()
    inboxes: dict[int, Inbox] = {}

    def on_system(sid, has_autopilot):
        inboxes[sid] = Inbox(loop, 64)
        return inboxes[sid]

    ingest = MavlinkIngest(cfg, on_system)
    await ingest.start()
    try:
        await feed(ingest)
        await asyncio.sleep(0.3)
        return ingest.report(), inboxes
    finally:
        await ingest.stop()


def test_link_urls():
    assert Link.parse("udpin://0.0.0.0:14550") == Link("udp", "0.0.0.0", 14550)
    assert Link.parse("tcp://127.0.0.1:5760").scheme == "tcp"
    assert Link.parse("serial:///dev/ttyUSB0:57600") == Link("serial", "", 0, "/dev/ttyUSB0", 57600)


def test_passive_udp_receives_and_never_sends(udp_port):
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.bind(("127.0.0.1", 0))
    sender.setblocking(False)

    async def feed(ingest):
        for k in range(30):
            for sid in (1, 2):
                sender.sendto(burst(sid, k), ("127.0.0.1", udp_port))
            await asyncio.sleep(0.02)

    report, inboxes = asyncio.run(_run(ServiceConfig(mavlink=(f"udpin://127.0.0.1:{udp_port}",)), feed))
    with pytest.raises(BlockingIOError):
        sender.recv(4096)
    assert sorted(inboxes) == [1, 2]
    assert report["outgoing_dropped_bytes"] > 0  # MAVSDK tried; nothing left the process
    items = list(inboxes[1]._items)
    names = {name for _, comp, name, _ in items}
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT"} <= names
    fields = json.loads(next(f for _, _, n, f in items if n == "GLOBAL_POSITION_INT"))
    assert fields["lat"] > 473977000


def test_mavsdk_callback_thread_keeps_its_python_thread_state(udp_port):
    """Each MAVSDK callback used to run in a new Python thread state (ctypes made and
    deleted one per call, with an mmap and munmap each): a thread-local set in one
    callback must still be there in the next."""
    tls, seen = threading.local(), {"calls": 0, "kept": 0, "threads": set()}

    class Probe(Inbox):
        def offer(self, item):
            seen["calls"] += 1
            seen["threads"].add(threading.get_ident())
            seen["kept"] += getattr(tls, "mark", False)
            tls.mark = True
            super().offer(item)

    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    async def main():
        loop = asyncio.get_running_loop()
        ingest = MavlinkIngest(ServiceConfig(mavlink=(f"udpin://127.0.0.1:{udp_port}",)),
                               lambda sid, _a: Probe(loop, 64))
        await ingest.start()
        try:
            for k in range(40):
                sender.sendto(burst(1, k), ("127.0.0.1", udp_port))
                await asyncio.sleep(0.01)
            await asyncio.sleep(0.3)
        finally:
            await ingest.stop()

    asyncio.run(main())
    assert seen["calls"] >= 40
    assert threading.get_ident() not in seen["threads"]  # MAVSDK's own thread(s)
    assert seen["kept"] == seen["calls"] - len(seen["threads"])


def test_allow_list_and_unknown_id_burst():
    async def feed(ingest):
        for k in range(5):
            ingest.feed(burst(7, k), "udp:a")
            for sid in range(20, 220):
                ingest.feed(burst(sid, k), "udp:b")
            await asyncio.sleep(0.02)

    report, inboxes = asyncio.run(_run(ServiceConfig(mavlink=(), allow_system_ids=(7,)), feed))
    assert sorted(inboxes) == [7]
    assert report["tracked_system_ids"] == 1
    assert report["unknown_id_frames"] == 200 * 5 * 2
    assert len(report["unknown_system_ids"]) <= 64  # reported, not tracked without limit


def test_max_vehicles_bounds_tracking():
    async def feed(ingest):
        for sid in range(1, 50):
            ingest.feed(burst(sid, 0), "udp:x")
        await asyncio.sleep(0.05)

    report, inboxes = asyncio.run(_run(ServiceConfig(mavlink=(), max_vehicles=10), feed))
    assert report["tracked_system_ids"] == 10 and len(inboxes) <= 10


def test_two_sources_claiming_one_system_id_are_reported():
    async def feed(ingest):
        for k in range(5):
            ingest.feed(burst(4, k), "udp:127.0.0.1:1000")
            ingest.feed(burst(4, k), "udp:127.0.0.1:2000")
            await asyncio.sleep(0.01)

    report, _ = asyncio.run(_run(ServiceConfig(mavlink=()), feed))
    assert report["conflicting_system_ids"] == {4: ["udp:127.0.0.1:1000", "udp:127.0.0.1:2000"]}
    assert report["conflict_frames"] == 10


def test_messages_no_tap_reads_never_reach_mavsdk():
    """A vehicle's other traffic (VFR_HUD, SYS_STATUS) is counted and kept from MAVSDK,
    and its positions still arrive."""
    from monitor.frames import split_frames

    fed: list[bytes] = []

    class Recorder:
        def __init__(self, mavsdk):
            self.mavsdk = mavsdk

        def pass_received_raw_bytes(self, data):
            fed.append(data)
            self.mavsdk.pass_received_raw_bytes(data)

        def __getattr__(self, name):
            return getattr(self.mavsdk, name)

    async def feed(ingest):
        ingest.mavsdk = Recorder(ingest.mavsdk)
        for k in range(10):
            buf, mav = vehicle(6)
            mav.vfr_hud_send(15.0, 15.2, 90, 50, 520.0, 0.5)
            mav.sys_status_send(1, 1, 1, 500, 12000, 1000, 80, 0, 0, 0, 0, 0, 0)
            ingest.feed(burst(6, k) + buf.take(), "udp:a")
            await asyncio.sleep(0.02)

    report, inboxes = asyncio.run(_run(ServiceConfig(mavlink=()), feed))
    ids = {f.message_id for data in fed for f in split_frames(data)[0]}
    assert ids == {mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}, ids
    assert report["frames_unused"] == 20
    names = [name for _, _, name, _ in inboxes[6]._items]
    assert names.count("GLOBAL_POSITION_INT") >= 5, names


def test_garbage_truncated_and_bad_crc_never_stop_ingest():
    good = burst(3, 1)
    buf, mav = vehicle(5)
    mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4)
    bad_crc = bytearray(buf.take())
    bad_crc[-1] ^= 0xFF

    async def feed(ingest):
        ingest.feed(b"\x00" * 100 + b"\xfd\x09", "udp:x")   # garbage + truncated frame
        ingest.feed(bytes(bad_crc), "udp:x")                  # a new id with a bad CRC
        ingest.feed(good, "udp:x")
        await asyncio.sleep(0.05)

    report, inboxes = asyncio.run(_run(ServiceConfig(mavlink=()), feed))
    assert report["garbage_bytes"] >= 100 and report["truncated_frames"] == 1
    assert 5 not in inboxes and 3 in inboxes


def test_dense_udp_traffic_reaches_mavsdk_whole(udp_port):
    """Datagrams arriving within ``HOLD_S`` of the last hand-over are gathered and handed
    to MAVSDK in a row: a fleet's interleaved bursts lose nothing."""
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.bind(("127.0.0.1", 0))
    vehicles = range(1, 41)

    dense = []

    async def feed(ingest):
        for _ in range(10):  # 800 datagrams a second: dense, so the reader holds from now on
            for sid in vehicles:
                sender.sendto(burst(sid, 0), ("127.0.0.1", udp_port))
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.3)
        for k in range(1, 21):
            for sid in vehicles:
                sender.sendto(burst(sid, k), ("127.0.0.1", udp_port))
            await asyncio.sleep(0.004)
        dense.append(ingest.dense)

    cfg = ServiceConfig(mavlink=(f"udpin://127.0.0.1:{udp_port}",))
    report, inboxes = asyncio.run(_run(cfg, feed))
    assert sorted(inboxes) == list(vehicles) and dense == [True]
    for sid, box in inboxes.items():
        ticks = {t // 100 for t in _positions(box)}
        assert set(range(1, 21)) <= ticks, (sid, sorted(ticks))


def _positions(box: Inbox) -> list[int]:
    return [json.loads(f)["time_boot_ms"] for _, _, n, f in box._items if n == "GLOBAL_POSITION_INT"]


def test_a_new_vehicles_first_messages_wait_for_its_tap():
    """MAVSDK reports a system at a heartbeat, and only then can a tap subscribe: what the
    system sent before, and with that heartbeat, still arrives, each message once, stamped
    with the time it was received."""
    def positions_only(sid: int, k: int) -> bytes:
        buf, mav = vehicle(sid)
        mav.global_position_int_send(k * 100, 473977420 + k, 85455940, 500000, 12000, 100, 0, 0, 9000)
        return buf.take()

    fed = []

    async def feed(ingest):
        for k in range(5):
            fed.append(time.time())
            ingest.feed(positions_only(9, k), "udp:a")
            await asyncio.sleep(0.05)
        ingest.feed(burst(9, 5), "udp:a")  # its first heartbeat, and a position after it
        await asyncio.sleep(0.3)
        ingest.feed(burst(9, 6), "udp:a")
        for k in range(300):  # a system that never says what it is: held, bounded
            ingest.feed(positions_only(11, k), "udp:b")

    report, inboxes = asyncio.run(_run(ServiceConfig(mavlink=()), feed))
    assert _positions(inboxes[9]) == [k * 100 for k in range(7)]
    stamps = [t for t, _, n, _ in inboxes[9]._items if n == "GLOBAL_POSITION_INT"][:5]
    assert stamps == pytest.approx(fed, abs=0.01)
    assert 11 not in inboxes and report["held_frames_dropped"] == 300 - HELD_FRAMES


def test_messages_carry_the_time_their_datagram_was_read():
    """Not the time MAVSDK delivered them, after the reader's hold; a frame MAVSDK drops (a
    bad checksum) leaves the stamps of the others in place."""
    t0 = time.time() - 5.0
    bad = bytearray(burst(9, 3))
    bad[-1] ^= 0xFF  # the position's checksum

    async def feed(ingest):
        ingest.feed(burst(9, 0), "udp:a")
        await asyncio.sleep(0.3)  # its tap
        ingest.feed_datagrams([(burst(9, k), "udp:a", t0 + k) for k in (1, 2)]
                              + [(bytes(bad), "udp:a", t0 + 3)]
                              + [(burst(9, k), "udp:a", t0 + k) for k in (4, 5)])

    _, inboxes = asyncio.run(_run(ServiceConfig(mavlink=()), feed))
    items = [(n, t) for t, _, n, _ in inboxes[9]._items][2:]  # after the first burst
    assert items == [(n, t0 + k) for k in (1, 2) for n in ("HEARTBEAT", "GLOBAL_POSITION_INT")] + [
        ("HEARTBEAT", t0 + 3)] + [(n, t0 + k) for k in (4, 5) for n in ("HEARTBEAT", "GLOBAL_POSITION_INT")]
    assert _positions(inboxes[9]) == [0, 100, 200, 400, 500]


def test_a_quiet_link_is_not_held(udp_port):
    """Ten vehicles at 10 Hz (100 datagrams a second) are handed to MAVSDK as they come."""
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sender.bind(("127.0.0.1", 0))
    dense = []

    async def feed(ingest):
        for k in range(8):
            for sid in range(1, 11):
                sender.sendto(burst(sid, k), ("127.0.0.1", udp_port))
                await asyncio.sleep(0.01)
        dense.append(ingest.dense)

    asyncio.run(_run(ServiceConfig(mavlink=(f"udpin://127.0.0.1:{udp_port}",)), feed))
    assert dense == [False]


def test_ingest_child_outbox_is_bounded_and_counts_per_vehicle():
    import os

    from monitor.ingest_process import _Outbox
    from monitor.pipe import read_frame

    r, w = os.pipe()
    out = _Outbox(w, maxlen=3)
    out.send(("report", {}))
    for i in range(5):
        out.add((7, (float(i), 1, "ATTITUDE", "{}")))  # nobody writes yet: a stalled parent
    assert out.dropped == {7: 3} and len(out.items) == 3
    out.thread.start()
    out.close()
    os.close(w)
    assert read_frame(r) == ("report", {})  # a control message is never dropped
    assert read_frame(r) == ("items", [(7, (3.0, 1, "ATTITUDE", "{}")), (7, (4.0, 1, "ATTITUDE", "{}"))])
    assert read_frame(r) is None
    os.close(r)
