"""Log sources: the time rule, tlog quirks, choosing a source by content, damage.

Every tlog here is written with pymavlink into ``tmp_path``; DataFlash quirks use text
DataFlash logs written by hand (the format DFReader_text reads).
"""

from __future__ import annotations

import io
import math
import os
import random
import struct
import threading

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from monitor.errors import LogFormatError
from monitor.sources import open_log
from monitor.sources.dataflash import DataFlashSource, gps_to_unix, quiet_output
from monitor.sources.tidy import sort_and_dedupe
from monitor.sources.timebase import TimeBase, align, assign_pieces, piece_offsets
from monitor.sources.tlog import TlogSource
from monitor.messages import TelemetrySample

BOOT_UNIX = 1_700_000_000.0  # when the simulated vehicle booted
LAT0, LON0, ALT0 = 47.0, 8.0, 500.0
M_PER_DEG_LAT = 111_195.0


# ------------------------------------------------------------------ writing tlogs

class Tlog:
    """A tlog being written: ``add(record_t, system, component, message)``."""

    def __init__(self, path):
        self.path = str(path)
        self.records: list[tuple[float, bytes]] = []
        self._links: dict[tuple[int, int], mavlink2.MAVLink] = {}

    def link(self, system: int, component: int) -> mavlink2.MAVLink:
        key = (system, component)
        if key not in self._links:
            self._links[key] = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
        return self._links[key]

    def add(self, record_t: float, system: int, component: int, msg) -> None:
        data = msg.pack(self.link(system, component))
        self.records.append((record_t, bytes(data)))

    def write(self, sort: bool = False) -> str:
        records = sorted(self.records, key=lambda r: r[0]) if sort else self.records
        with open(self.path, "wb") as fh:
            for record_t, data in records:
                fh.write(struct.pack(">Q", int(round(record_t * 1e6))) + data)
        return self.path


def heartbeat(autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA, kind=mavlink2.MAV_TYPE_QUADROTOR):
    return mavlink2.MAVLink_heartbeat_message(kind, autopilot, 0, 0, 4, 3)


def gpi(boot_s: float, lat: float, lon: float, alt: float, vn=10.0, ve=0.0, vd=0.0):
    return mavlink2.MAVLink_global_position_int_message(
        int(round(boot_s * 1e3)), int(round(lat * 1e7)), int(round(lon * 1e7)),
        int(round(alt * 1e3)), int(round((alt - ALT0) * 1e3)),
        int(round(vn * 100)), int(round(ve * 100)), int(round(vd * 100)), 0)


def attitude(boot_s: float, roll=0.1, pitch=0.05, yaw=1.0):
    return mavlink2.MAVLink_attitude_message(int(round(boot_s * 1e3)), roll, pitch, yaw, 0, 0, 0)


def pressure(boot_s: float, hpa=955.0):
    return mavlink2.MAVLink_scaled_pressure_message(int(round(boot_s * 1e3)), hpa, 0.0, 2000)


def position_north(boot_s: float, speed=10.0) -> tuple[float, float, float]:
    """A vehicle flying north at ``speed`` from (LAT0, LON0, ALT0)."""
    return LAT0 + speed * boot_s / M_PER_DEG_LAT, LON0, ALT0


def fly(log: Tlog, system=1, component=1, seconds=20.0, rate_hz=10.0, boot_unix=BOOT_UNIX,
        boot_start_s=5.0, delay=lambda i: 0.02, heartbeat_message=True, with_extras=True):
    """A straight flight north: HEARTBEAT 1 Hz, GPI/ATTITUDE/SCALED_PRESSURE at rate_hz."""
    n = int(seconds * rate_hz)
    for i in range(n):
        boot_s = boot_start_s + i / rate_hz
        record = boot_unix + boot_s + delay(i)
        if heartbeat_message and i % int(rate_hz) == 0:
            log.add(record, system, component, heartbeat())
        if with_extras:
            log.add(record, system, component, attitude(boot_s))
            log.add(record, system, component, pressure(boot_s))
        log.add(record, system, component, gpi(boot_s, *position_north(boot_s)))
    return n


def read_all(path, report=None):
    report = {} if report is None else report
    return list(TlogSource().read(str(path), report)), report


# ------------------------------------------------------------------ the time rule (pure)

def test_align_places_the_vehicle_clock_by_the_low_end_of_the_delays():
    rng = np.random.default_rng(1)
    vehicle = np.arange(0.1, 300.0, 0.1)  # 0 means "no vehicle time"
    # Radio buffering: mostly small delays, bursts of up to 1.5 s, never negative.
    delay = rng.exponential(0.05, len(vehicle)) + (rng.random(len(vehicle)) < 0.2) * 1.5
    record = BOOT_UNIX + vehicle + delay
    t, pieces = align(record, vehicle)
    assert set(pieces) == {0}
    err = t - (BOOT_UNIX + vehicle)
    assert np.abs(err).max() < 0.01
    assert np.abs(record - (BOOT_UNIX + vehicle)).max() > 1.0  # the record times were off


def test_a_reboot_starts_a_new_piece_with_its_own_offset():
    first = np.arange(10.0, 100.0, 0.5)
    second = np.arange(0.5, 50.0, 0.5)  # the clock restarted
    vehicle = np.concatenate([first, second])
    truth = np.concatenate([BOOT_UNIX + first, BOOT_UNIX + 200.0 + second])
    record = truth + 0.03
    pieces = assign_pieces(record, vehicle)
    assert pieces.tolist() == [0] * len(first) + [1] * len(second)
    offsets = piece_offsets(record, vehicle, pieces)
    assert offsets[0] == pytest.approx(BOOT_UNIX + 0.03)
    assert offsets[1] == pytest.approx(BOOT_UNIX + 200.03)
    t, _ = align(record, vehicle)
    assert np.allclose(t, truth + 0.03)


def test_a_clock_jump_and_a_reboot_hidden_in_a_log_gap_start_new_pieces():
    vehicle = np.concatenate([np.arange(1.0, 31.0), np.arange(31.0, 61.0) + 1e9])  # → GPS time
    record = BOOT_UNIX + np.arange(0.0, 60.0)
    assert assign_pieces(record, vehicle).tolist() == [0] * 30 + [1] * 30
    # Rebooted while the log was not recording: the new uptime is larger than the old one.
    vehicle = np.concatenate([np.arange(1.0, 31.0), np.arange(100.0, 130.0)])
    record = np.concatenate([BOOT_UNIX + np.arange(0.0, 30.0), BOOT_UNIX + 3600 + np.arange(100.0, 130.0)])
    assert assign_pieces(record, vehicle).tolist() == [0] * 30 + [1] * 30


def test_messages_without_vehicle_time_or_a_stuck_clock_keep_their_record_time():
    record = BOOT_UNIX + np.arange(0.0, 100.0)
    t, pieces = align(record, np.full(100, np.nan))
    assert np.array_equal(t, record) and set(pieces) == {-1}
    t, _ = align(record, np.full(100, 42.0))  # the clock never moves: not trusted
    assert np.array_equal(t, record)


def test_timebase_two_passes_match_align():
    rng = np.random.default_rng(7)
    vehicle = np.concatenate([np.arange(1.0, 40.0, 0.2), np.arange(0.1, 20.0, 0.2)])
    record = np.concatenate([BOOT_UNIX + np.arange(1.0, 40.0, 0.2),
                             BOOT_UNIX + 100 + np.arange(0.1, 20.0, 0.2)])
    record = record + rng.exponential(0.2, len(record))
    tb = TimeBase()
    for r, v in zip(record, vehicle):
        tb.observe("clock", r, v)
    tb.fit()
    placed = np.array([tb.place("clock", r, v)[0] for r, v in zip(record, vehicle)])
    expected, _ = align(record, vehicle)
    assert np.allclose(placed, expected)
    assert tb.pieces() == {"clock": 2}


@settings(max_examples=40, deadline=None)
@given(offset=st.floats(1e9, 2e9), n=st.integers(120, 400),
       seed=st.integers(0, 2**32 - 1), burst=st.floats(0.0, 3.0))
def test_placed_times_never_lead_the_records_by_more_than_the_low_end(offset, n, seed, burst):
    rng = np.random.default_rng(seed)
    vehicle = np.sort(rng.uniform(1.0, 1000.0, n))
    delay = rng.exponential(0.02, n) + burst * (rng.random(n) < 0.5)
    record = offset + vehicle + delay
    t, _ = align(record, vehicle)
    # Placed on the low end: at most ~1 % of records come before their placed time,
    # and the placed times keep the vehicle clock's spacing exactly.
    assert np.mean(record < t - 1e-6) <= 0.02 + 1.0 / n
    assert np.allclose(np.diff(t), np.diff(vehicle), rtol=0, atol=1e-6)


# ------------------------------------------------------------------ tlog basics

def test_a_simple_tlog_round_trips(tmp_path):
    log = Tlog(tmp_path / "simple.tlog")
    n = fly(log)
    samples, report = read_all(log.write())
    assert len(samples) == n
    assert all(s.vehicle_id == 1 for s in samples)
    t = np.array([s.t_s for s in samples])
    assert np.all(np.diff(t) > 0)
    # The link's constant 20 ms delay is indistinguishable from the vehicle's boot time.
    truth = BOOT_UNIX + 0.02 + 5.0 + np.arange(n) / 10.0
    assert np.abs(t - truth).max() < 1e-3
    s = samples[50]
    assert s.lat_deg == pytest.approx(position_north(10.0)[0], abs=1e-7)
    assert s.vn_m_s == pytest.approx(10.0) and s.press_hpa == pytest.approx(955.0)
    assert s.roll_rad == pytest.approx(0.1) and s.time_boot_s == pytest.approx(10.0)
    assert report.get("reboot", 0) == 0


def test_radio_buffering_does_not_move_the_placed_times(tmp_path):
    rng = random.Random(3)
    delays = [0.01 + rng.expovariate(20) + (1.2 if (i // 20) % 3 == 0 else 0.0)
              for i in range(400)]
    log = Tlog(tmp_path / "buffered.tlog")
    n = fly(log, seconds=40, delay=lambda i: delays[i])
    samples, _ = read_all(log.write())
    assert len(samples) == n
    truth = BOOT_UNIX + 0.01 + 5.0 + np.arange(n) / 10.0  # 10 ms: the smallest delay
    assert np.abs(np.array([s.t_s for s in samples]) - truth).max() < 0.01


def test_a_reboot_mid_log(tmp_path):
    log = Tlog(tmp_path / "reboot.tlog")
    fly(log, seconds=30, boot_start_s=100.0)
    # Rebooted 10 s after the first part ended: the clock restarts at 2 s.
    fly(log, seconds=30, boot_start_s=2.0, boot_unix=BOOT_UNIX + 100.0 + 30.0 + 10.0 - 2.0)
    samples, report = read_all(log.write())
    assert report["reboot"] == 1
    assert len(samples) == 600
    t = np.array([s.t_s for s in samples])
    assert np.all(np.diff(t) > 0)
    assert t[299] == pytest.approx(BOOT_UNIX + 0.02 + 100.0 + 29.9, abs=1e-3)
    assert t[300] == pytest.approx(BOOT_UNIX + 0.02 + 140.0, abs=1e-3)
    assert samples[300].time_boot_s == pytest.approx(2.0)


def test_several_systems_only_autopilots_are_vehicles(tmp_path):
    log = Tlog(tmp_path / "many.tlog")
    fly(log, system=1, component=1, seconds=10)
    fly(log, system=2, component=1, seconds=10, heartbeat_message=False)  # no HEARTBEAT: comp 1
    gimbal = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GIMBAL,
                                                mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    gcs = mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS,
                                             mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3)
    for i in range(100):
        boot_s = 5.0 + i / 10
        record = BOOT_UNIX + boot_s + 0.02
        log.add(record, 1, 154, gimbal)  # a gimbal on the vehicle, with its own attitude
        log.add(record, 1, 154, attitude(boot_s, roll=1.5, pitch=-1.0, yaw=3.0))
        log.add(record, 255, 190, gcs)  # the ground station's own heartbeat
        log.add(record, 51, 68, mavlink2.MAVLink_radio_status_message(200, 180, 90, 3, 2, 0, 0))
        # A companion computer sends a position of its own: not a vehicle.
        log.add(record, 1, 191, mavlink2.MAVLink_heartbeat_message(
            mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 4, 3))
        log.add(record, 1, 191, gpi(boot_s, 10.0, 10.0, 10.0))
    samples, report = read_all(log.write(sort=True))
    by_vehicle = {}
    for s in samples:
        by_vehicle.setdefault(s.vehicle_id, []).append(s)
    assert sorted(by_vehicle) == [1, 2]
    assert len(by_vehicle[1]) == len(by_vehicle[2]) == 100
    assert all(s.roll_rad == pytest.approx(0.1) for s in by_vehicle[1])  # not the gimbal's
    assert all(abs(s.lat_deg - LAT0) < 0.01 for s in samples)  # not the companion's
    assert report["other_component"] == 200  # gimbal ATTITUDE + companion GPI
    t = [s.t_s for s in samples]
    assert t == sorted(t)


def test_no_fix_and_unhealthy_fix_are_skipped_and_counted(tmp_path):
    log = Tlog(tmp_path / "nofix.tlog")
    for i in range(50):
        boot_s = 5.0 + i / 10
        record = BOOT_UNIX + boot_s + 0.02
        lat, lon, alt = position_north(boot_s)
        if 10 <= i < 20:
            lat = lon = 0.0  # no fix
        log.add(record, 1, 1, gpi(boot_s, lat, lon, alt))
    # A second vehicle with GPS_RAW_INT only (a radio that strips GLOBAL_POSITION_INT).
    for i in range(50):
        boot_s = 5.0 + i / 5
        lat, lon, alt = position_north(boot_s)
        fix = 1 if i < 10 else 3  # no 3-D fix for the first 2 s
        log.add(BOOT_UNIX + boot_s + 0.05, 2, 1, mavlink2.MAVLink_gps_raw_int_message(
            int(boot_s * 1e6), fix, int(lat * 1e7), int(lon * 1e7), int(alt * 1e3),
            100, 100, 1000, 0, 12))
    samples, report = read_all(log.write(sort=True))
    one = [s for s in samples if s.vehicle_id == 1]
    two = [s for s in samples if s.vehicle_id == 2]
    assert len(one) == 40 and len(two) == 40
    assert report["no_fix"] == 20
    assert all(s.lat_deg != 0 for s in samples)
    assert two[0].vn_m_s == pytest.approx(10.0) and math.isnan(two[0].vd_m_s)


def test_duplicated_and_out_of_order_records(tmp_path):
    log = Tlog(tmp_path / "dup.tlog")
    fly(log, seconds=10, with_extras=False, heartbeat_message=False)
    records = log.records
    records.insert(30, records[29])  # the same message recorded twice
    records.insert(60, records[59])
    records[70], records[71] = records[71], records[70]  # swapped on the link
    samples, report = read_all(log.write())
    assert report["duplicate"] == 2
    assert report["out_of_order"] == 1
    t = np.array([s.t_s for s in samples])
    assert len(samples) == 100 and np.all(np.diff(t) > 0)


def test_position_at_1_hz_with_attitude_at_50_hz(tmp_path):
    log = Tlog(tmp_path / "slow.tlog")
    for k in range(60 * 50):
        boot_s = 5.0 + k / 50
        record = BOOT_UNIX + boot_s + 0.01
        log.add(record, 1, 1, attitude(boot_s, roll=0.001 * k))
        if k % 50 == 49:
            log.add(record, 1, 1, gpi(boot_s, *position_north(boot_s)))
    samples, _ = read_all(log.write())
    assert len(samples) == 60
    assert np.allclose(np.diff([s.t_s for s in samples]), 1.0)
    # each position carries the attitude sent with it (the newest)
    assert samples[0].roll_rad == pytest.approx(0.049, abs=1e-6)
    assert samples[-1].roll_rad == pytest.approx(0.001 * (60 * 50 - 1), abs=1e-6)


def test_missing_messages_leave_fields_nan(tmp_path):
    log = Tlog(tmp_path / "bare.tlog")
    fly(log, seconds=5, with_extras=False)
    samples, _ = read_all(log.write())
    assert len(samples) == 50
    for name in ("press_hpa", "roll_rad", "gyro_x_rad_s", "acc_z_m_s2"):
        assert all(math.isnan(getattr(s, name)) for s in samples), name
    assert all(math.isfinite(s.vn_m_s) for s in samples)


def test_velocity_garbage_zero_while_moving_and_absent(tmp_path):
    log = Tlog(tmp_path / "velocity.tlog")
    for i in range(100):
        boot_s = 5.0 + i / 10
        record = BOOT_UNIX + boot_s + 0.02
        lat, lon, alt = position_north(boot_s)
        if 20 <= i < 30:
            msg = gpi(boot_s, lat, lon, alt, vn=320.0)  # garbage, past any drone
        elif 50 <= i < 60:
            msg = gpi(boot_s, lat, lon, alt, vn=0.0)  # zero while flying 10 m/s
        else:
            msg = gpi(boot_s, lat, lon, alt)
        log.add(record, 1, 1, msg)
    # GPS_RAW_INT with the velocity unknown (65535), from a vehicle without GPI.
    for i in range(30):
        boot_s = 5.0 + i / 5
        lat, lon, alt = position_north(boot_s)
        log.add(BOOT_UNIX + boot_s, 2, 1, mavlink2.MAVLink_gps_raw_int_message(
            int(boot_s * 1e6), 3, int(lat * 1e7), int(lon * 1e7), int(alt * 1e3),
            100, 100, 65535, 65535, 12))
    samples, report = read_all(log.write(sort=True))
    one = [s for s in samples if s.vehicle_id == 1]
    assert len(one) == 100  # every position kept
    assert report["velocity_garbage"] == 10
    assert report["velocity_zero_while_moving"] == 10
    blank = [i for i, s in enumerate(one) if math.isnan(s.vn_m_s)]
    assert blank == list(range(20, 30)) + list(range(50, 60))
    two = [s for s in samples if s.vehicle_id == 2]
    assert len(two) == 30 and all(math.isnan(s.vn_m_s) for s in two)


def test_a_bad_checksum_is_counted(tmp_path):
    log = Tlog(tmp_path / "crc.tlog")
    fly(log, seconds=5, with_extras=False, heartbeat_message=False)
    t, data = log.records[10]
    log.records[10] = (t, data[:-3] + bytes([data[-3] ^ 0xFF]) + data[-2:])  # payload byte
    samples, report = read_all(log.write())
    assert report["bad_crc"] == 1 and len(samples) == 49


# ------------------------------------------------------------------ damage

def test_a_truncated_tlog_yields_what_was_read_then_one_line(tmp_path):
    log = Tlog(tmp_path / "cut.tlog")
    fly(log, seconds=10, with_extras=False, heartbeat_message=False)
    path = log.write()
    data = open(path, "rb").read()
    record = len(data) // 100
    cut = tmp_path / "cut-mid.tlog"
    cut.write_bytes(data[: 60 * record + record // 2])  # in the middle of record 61
    seen = []
    with pytest.raises(LogFormatError, match="truncated") as info:
        for s in TlogSource().read(str(cut), {}):
            seen.append(s)
    assert len(seen) == 60
    assert "\n" not in str(info.value)


def test_garbage_in_the_middle_is_skipped_and_counted(tmp_path):
    log = Tlog(tmp_path / "garbage.tlog")
    fly(log, seconds=10, with_extras=False, heartbeat_message=False)
    path = log.write()
    data = open(path, "rb").read()
    record = len(data) // 100
    bad = tmp_path / "garbage-mid.tlog"
    bad.write_bytes(data[: 40 * record] + b"\x00\x13garbage-from-a-serial-link" * 5
                    + data[40 * record:])
    samples, report = read_all(bad)
    assert len(samples) == 100 and report["bad_record"] >= 1


@pytest.mark.parametrize("content", [
    b"This is a text file, not a flight log at all.\n" * 50,
    bytes(range(256)) * 20,
    b"",
], ids=["text", "binary", "empty"])
def test_not_a_log_at_all_is_one_clear_line(tmp_path, content):
    path = tmp_path / "flight.tlog"
    path.write_bytes(content)
    with pytest.raises(LogFormatError) as info:
        open_log(str(path))
    assert "\n" not in str(info.value) and str(path) in str(info.value)
    with pytest.raises(LogFormatError):
        list(TlogSource().read(str(path), {}))


def test_a_missing_log_is_one_clear_line(tmp_path):
    with pytest.raises(LogFormatError, match="cannot open"):
        open_log(str(tmp_path / "nowhere.tlog"))


# ------------------------------------------------------------------ chosen by content

def test_sources_are_chosen_by_content_not_extension(tmp_path):
    log = Tlog(tmp_path / "actually-a-tlog.bin")
    fly(log, seconds=2)
    name, source = open_log(log.write())
    assert name == "tlog" and isinstance(source, TlogSource)
    ulog = tmp_path / "actually-a-ulog.tlog"
    ulog.write_bytes(b"ULog\x01\x12\x35\x01" + b"\x00" * 64)
    assert open_log(str(ulog))[0] == "ulog"
    flash = tmp_path / "actually-dataflash.tlog"
    flash.write_bytes(b"\xa3\x95\x80\x80\x59" + b"\x00" * 100)
    assert open_log(str(flash))[0] == "dataflash"
    text = tmp_path / "flight.log"
    text.write_text("FMT, 128, 89, FMT, BBnNZ, Type,Length,Name,Format,Columns\n")
    assert open_log(str(text))[0] == "dataflash"


# ------------------------------------------------------------------ tidy (pure)

def _s(t: float, lat: float = LAT0) -> TelemetrySample:
    return TelemetrySample(1, t, lat, LON0, ALT0)


def test_sort_and_dedupe_counts():
    report: dict[str, int] = {}
    out = sort_and_dedupe([_s(1.0), _s(2.0), _s(2.0), _s(1.5), _s(3.0), _s(3.0 + 1e-9)], report)
    assert [s.t_s for s in out] == [1.0, 1.5, 2.0, 3.0]
    assert report == {"out_of_order": 1, "duplicate": 2}


# ------------------------------------------------------------------ DataFlash quirks (text logs)

DF_FORMATS = """FMT, 128, 89, FMT, BBnNZ, Type,Length,Name,Format,Columns
FMT, 130, 45, GPS, QBIHBcLLeffffB, TimeUS,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U
FMT, 131, 30, ATT, QccccCCCC, TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw
FMT, 132, 30, BARO, QffcfI, TimeUS,Alt,Press,Temp,CRt,SMS
"""


def _gps_line(t_us: int, status: int, lat: float, speed: float = 10.0) -> str:
    gms = 400_000_000 + t_us // 1000
    return (f"GPS, {t_us}, {status}, {gms}, 2200, 12, 0.8, {lat:.7f}, {LON0:.7f}, {ALT0:.2f}, "
            f"{speed:.2f}, 0.00, 0.00, 0.0, 1\n")


def test_dataflash_text_log_with_no_fix_and_missing_messages(tmp_path):
    lines = [DF_FORMATS]
    for i in range(50):
        t_us = 10_000_000 + i * 200_000
        status = 1 if i < 10 else 3
        lat = position_north(i * 0.2)[0]
        lines.append(f"ATT, {t_us - 5000}, 0, 5.0, 0, 2.0, 0, 350.0, 0, 0\n")
        lines.append(_gps_line(t_us, status, lat))
    path = tmp_path / "flight.log"  # no POS, no IMU, no BARO
    path.write_text("".join(lines))
    name, source = open_log(str(path))
    assert name == "dataflash"
    report: dict[str, int] = {}
    samples = list(source.read(str(path), report))
    assert len(samples) == 40 and report["no_fix"] == 10
    s = samples[0]
    assert s.roll_rad == pytest.approx(math.radians(5.0))
    assert s.yaw_rad == pytest.approx(math.radians(-10.0))
    assert s.vn_m_s == pytest.approx(10.0) and math.isnan(s.press_hpa)
    assert math.isnan(s.gyro_x_rad_s)
    # placed on UTC by the GPS week and milliseconds
    expected = gps_to_unix(np.array([2200]), np.array([400_000_000 + 12_000]))[0]
    assert s.t_s == pytest.approx(expected, abs=1e-3)


def test_dataflash_velocity_garbage_keeps_the_position(tmp_path):
    lines = [DF_FORMATS]
    for i in range(30):
        t_us = 10_000_000 + i * 200_000
        lines.append(_gps_line(t_us, 3, position_north(i * 0.2)[0],
                               speed=900.0 if i == 10 else 10.0))
    path = tmp_path / "garbage-velocity.log"
    path.write_text("".join(lines))
    report: dict[str, int] = {}
    samples = list(DataFlashSource().read(str(path), report))
    assert len(samples) == 30 and report["velocity_garbage"] == 1
    assert math.isnan(samples[10].vn_m_s) and samples[11].vn_m_s == pytest.approx(10.0)


def test_dataflash_text_log_cut_mid_line(tmp_path):
    lines = [DF_FORMATS] + [_gps_line(10_000_000 + i * 200_000, 3, position_north(i * 0.2)[0])
                            for i in range(20)]
    text = "".join(lines)
    path = tmp_path / "cut.log"
    path.write_text(text[:-25])
    seen = []
    with pytest.raises(LogFormatError, match="truncated"):
        for s in DataFlashSource().read(str(path), {}):
            seen.append(s)
    assert len(seen) == 19


# ------------------------------------------------------------------ ULog quirks (written here)

class ULogWriter:
    """The smallest ULog a parser accepts: header, formats, subscriptions, data."""

    TYPES = {"uint64_t": "Q", "int32_t": "i", "uint8_t": "B", "float": "f", "double": "d"}

    def __init__(self):
        self.defs = b""
        self.data = b""
        self.topics: dict[str, tuple[int, list[tuple[str, str]]]] = {}

    @staticmethod
    def _msg(kind: bytes, payload: bytes) -> bytes:
        return struct.pack("<HB", len(payload), kind[0]) + payload

    def topic(self, name: str, fields: list[tuple[str, str]]) -> None:
        spec = f"{name}:" + "".join(f"{kind} {field};" for kind, field in fields)
        self.defs += self._msg(b"F", spec.encode())
        msg_id = len(self.topics)
        self.topics[name] = (msg_id, fields)

    def add(self, name: str, **values) -> None:
        msg_id, fields = self.topics[name]
        fmt = "<" + "".join(self.TYPES[kind] for kind, _ in fields)
        payload = struct.pack(fmt, *(values[field] for _, field in fields))
        self.data += self._msg(b"D", struct.pack("<H", msg_id) + payload)

    def write(self, path) -> str:
        header = b"ULog\x01\x12\x35\x01" + struct.pack("<Q", 0)
        flags = self._msg(b"B", bytes(16) + bytes(24))
        subs = b"".join(self._msg(b"A", struct.pack("<BH", 0, msg_id) + name.encode())
                        for name, (msg_id, _) in self.topics.items())
        with open(path, "wb") as fh:
            fh.write(header + flags + self.defs + subs + self.data)
        return str(path)


GPS_FIELDS = [("uint64_t", "timestamp"), ("uint64_t", "time_utc_usec"), ("int32_t", "lat"),
              ("int32_t", "lon"), ("int32_t", "alt"), ("float", "vel_n_m_s"),
              ("float", "vel_e_m_s"), ("float", "vel_d_m_s"), ("uint8_t", "fix_type"),
              ("uint8_t", "vel_ned_valid")]


def _ulog_gps_flight(path, fix=lambda i: 3, utc=True, velocity=lambda i: (10.0, 0.0, 0.0)):
    w = ULogWriter()
    w.topic("vehicle_gps_position", GPS_FIELDS)
    for i in range(50):
        boot_us = 20_000_000 + i * 200_000
        lat, lon, alt = position_north(i * 0.2)
        vn, ve, vd = velocity(i)
        w.add("vehicle_gps_position", timestamp=boot_us,
              time_utc_usec=int((BOOT_UNIX + boot_us * 1e-6) * 1e6) if utc else 0,
              lat=int(lat * 1e7), lon=int(lon * 1e7), alt=int(alt * 1e3),
              vel_n_m_s=vn, vel_e_m_s=ve, vel_d_m_s=vd, fix_type=fix(i), vel_ned_valid=1)
    return w.write(path)


def test_ulog_gps_only_with_no_fix_and_no_baro_or_imu(tmp_path):
    from monitor.sources.ulog import ULogSource

    path = _ulog_gps_flight(tmp_path / "gps.ulg", fix=lambda i: 2 if i < 10 else 3)
    name, source = open_log(path)
    assert name == "ulog" and isinstance(source, ULogSource)
    report: dict[str, int] = {}
    samples = list(source.read(path, report))
    assert len(samples) == 40 and report["no_fix"] == 10
    s = samples[0]
    assert s.t_s == pytest.approx(BOOT_UNIX + 22.0, abs=1e-6)  # GPS UTC time
    assert s.vn_m_s == pytest.approx(10.0)
    assert math.isnan(s.press_hpa) and math.isnan(s.roll_rad) and math.isnan(s.gyro_x_rad_s)


def test_ulog_without_utc_time_uses_the_documented_epoch(tmp_path):
    from monitor.sources.ulog import FALLBACK_EPOCH_S, ULogSource

    path = _ulog_gps_flight(tmp_path / "noutc.ulg", utc=False)
    report: dict[str, int] = {}
    samples = list(ULogSource().read(path, report))
    assert report["no_utc_time"] == 1
    assert samples[0].t_s == pytest.approx(FALLBACK_EPOCH_S + 20.0)


def test_ulog_garbage_velocity_keeps_the_position(tmp_path):
    from monitor.sources.ulog import ULogSource

    path = _ulog_gps_flight(tmp_path / "vel.ulg",
                            velocity=lambda i: (float("nan") if i == 5 else 1e6 if i == 6
                                                else 10.0, 0.0, 0.0))
    report: dict[str, int] = {}
    samples = list(ULogSource().read(path, report))
    assert len(samples) == 50
    assert math.isnan(samples[5].vn_m_s)  # NaN: not known (no count: not garbage)
    assert math.isnan(samples[6].vn_m_s) and report["velocity_garbage"] == 1


def test_ulog_truncated_mid_message(tmp_path):
    from monitor.sources.ulog import ULogSource

    path = _ulog_gps_flight(tmp_path / "whole.ulg")
    data = open(path, "rb").read()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[:-20])
    seen = []
    with pytest.raises(LogFormatError, match="truncated ULog"):
        for s in ULogSource().read(str(cut), {}):
            seen.append(s)
    assert len(seen) == 49


def test_ulog_ekf_position_while_the_gps_has_no_fix_is_unhealthy(tmp_path):
    from monitor.sources.ulog import ULogSource

    w = ULogWriter()
    w.topic("vehicle_gps_position", GPS_FIELDS)
    w.topic("vehicle_global_position", [("uint64_t", "timestamp"), ("double", "lat"),
                                        ("double", "lon"), ("float", "alt"),
                                        ("uint8_t", "dead_reckoning")])
    for i in range(50):
        boot_us = 20_000_000 + i * 200_000
        lat, lon, alt = position_north(i * 0.2)
        w.add("vehicle_gps_position", timestamp=boot_us - 1000,
              time_utc_usec=int((BOOT_UNIX + boot_us * 1e-6) * 1e6),
              lat=int(lat * 1e7), lon=int(lon * 1e7), alt=int(alt * 1e3), vel_n_m_s=10.0,
              vel_e_m_s=0.0, vel_d_m_s=0.0, fix_type=0 if 20 <= i < 30 else 3, vel_ned_valid=1)
        w.add("vehicle_global_position", timestamp=boot_us, lat=lat, lon=lon, alt=alt,
              dead_reckoning=1 if i == 40 else 0)
    path = w.write(tmp_path / "ekf.ulg")
    report: dict[str, int] = {}
    samples = list(ULogSource().read(path, report))
    assert report["unhealthy_fix"] == 11 and len(samples) == 39
    assert samples[0].lat_deg == pytest.approx(LAT0)  # the EKF's position, as a double


def test_dataflash_pos_while_the_gps_has_no_fix_is_unhealthy(tmp_path):
    lines = [DF_FORMATS, "FMT, 133, 31, POS, QLLf, TimeUS,Lat,Lng,Alt\n"]
    for i in range(40):
        t_us = 10_000_000 + i * 100_000
        lat = position_north(i * 0.1)[0]
        if i % 2 == 0:
            lines.append(_gps_line(t_us - 1000, 1 if 10 <= i < 20 else 3, lat))
        lines.append(f"POS, {t_us}, {lat:.7f}, {LON0:.7f}, {ALT0:.2f}\n")
    path = tmp_path / "pos.log"
    path.write_text("".join(lines))
    report: dict[str, int] = {}
    samples = list(DataFlashSource().read(str(path), report))
    assert report["unhealthy_fix"] == 10 and len(samples) == 30
    assert samples[0].vn_m_s == pytest.approx(10.0)  # velocity from the GPS


def test_quiet_output_from_two_threads_keeps_each_readers_chatter():
    sinks = [io.StringIO(), io.StringIO()]

    def chatter(i: int) -> None:
        with quiet_output(sinks[i]):
            for _ in range(50):
                os.write(1, f"reader {i}\n".encode())  # as DFReader's C indexer does

    threads = [threading.Thread(target=chatter, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i, sink in enumerate(sinks):
        assert sink.getvalue() == f"reader {i}\n" * 50


LOCAL_FIELDS = [("uint64_t", "timestamp"), ("float", "x"), ("float", "y"), ("float", "z"),
                ("float", "vx"), ("float", "vy"), ("float", "vz"), ("uint8_t", "xy_valid"),
                ("uint8_t", "z_valid"), ("uint8_t", "v_xy_valid"), ("uint8_t", "v_z_valid"),
                ("uint8_t", "xy_global"), ("double", "ref_lat"), ("double", "ref_lon"), ("float", "ref_alt")]


@pytest.mark.parametrize("with_ref", [True, False], ids=["reference_point", "no_reference"])
def test_ulog_without_gnss_uses_the_local_position(tmp_path, with_ref):
    """An indoor flight (motion capture or vision): no GPS, no global position, only
    vehicle_local_position: its positions, about the EKF's reference point or the
    documented origin, with no receiver-bias floor."""
    from monitor.geo import LocalFrame
    from monitor.convert import LOCAL_ORIGIN
    from monitor.sources.ulog import ULogSource

    w = ULogWriter()
    w.topic("vehicle_local_position", LOCAL_FIELDS)
    for i in range(60):
        w.add("vehicle_local_position", timestamp=5_000_000 + i * 50_000, x=0.05 * i, y=-0.02 * i, z=-1.5,
              vx=1.0, vy=-0.4, vz=0.0, xy_valid=int(i != 7), z_valid=1, v_xy_valid=1, v_z_valid=1,
              xy_global=int(with_ref), ref_lat=52.0 if with_ref else 0.0, ref_lon=4.0 if with_ref else 0.0,
              ref_alt=10.0 if with_ref else 0.0)
    path = w.write(tmp_path / "indoor.ulg")
    source, report = ULogSource(), {}
    samples = list(source.read(path, report))
    assert len(samples) == 59 and report["invalid_local_position"] == 1 and report["local_position_only"] == 1
    assert source.position_sigma_m == {1: 0.0}
    origin = (52.0, 4.0, 10.0) if with_ref else LOCAL_ORIGIN
    e, n, u = LocalFrame(*origin).to_enu(samples[-1].lat_deg, samples[-1].lon_deg, samples[-1].alt_m)
    assert (float(e), float(n), float(u)) == pytest.approx((-0.02 * 59, 0.05 * 59, 1.5), abs=1e-3)
    assert (samples[-1].vn_m_s, samples[-1].ve_m_s) == pytest.approx((1.0, -0.4))


def test_a_tlog_vehicle_with_local_positions_only(tmp_path):
    """Indoors (motion capture into the autopilot): LOCAL_POSITION_NED and no global
    position. It is read about the GPS_GLOBAL_ORIGIN it sent; a second vehicle with
    global positions in the same log is read as before, its LOCAL_POSITION_NED ignored."""
    from monitor.geo import LocalFrame

    log = Tlog(tmp_path / "indoor.tlog")
    log.add(BOOT_UNIX + 1.0, 1, 1, heartbeat())
    log.add(BOOT_UNIX + 1.0, 2, 1, heartbeat())
    log.add(BOOT_UNIX + 1.1, 1, 1, mavlink2.MAVLink_gps_global_origin_message(int(52e7), int(4e7), 10_000))
    for i in range(50):
        boot_s, record_t = 2.0 + 0.1 * i, BOOT_UNIX + 2.02 + 0.1 * i
        log.add(record_t, 1, 1, mavlink2.MAVLink_local_position_ned_message(
            int(boot_s * 1e3), 0.1 * i, 0.05 * i, -1.2, 1.0, 0.5, 0.0))
        log.add(record_t, 2, 1, gpi(boot_s, *position_north(boot_s)))
        log.add(record_t, 2, 1, mavlink2.MAVLink_local_position_ned_message(int(boot_s * 1e3), 9.0, 9.0, -9.0, 0, 0, 0))
    path = log.write()
    source, report = TlogSource(), {}
    samples = list(source.read(path, report))
    mine = [s for s in samples if s.vehicle_id == 1]
    assert len(mine) == 50 and len(samples) == 100 and report["local_position_only"] == 1
    assert source.position_sigma_m == {1: 0.0}
    e, n, u = LocalFrame(52.0, 4.0, 10.0).to_enu(mine[-1].lat_deg, mine[-1].lon_deg, mine[-1].alt_m)
    assert (float(e), float(n), float(u)) == pytest.approx((0.05 * 49, 0.1 * 49, 1.2), abs=1e-3)
    assert (mine[-1].vn_m_s, mine[-1].ve_m_s) == pytest.approx((1.0, 0.5))
    other = [s for s in samples if s.vehicle_id == 2][-1]
    assert other.lat_deg == pytest.approx(position_north(2.0 + 4.9)[0], abs=1e-7)


def _sitl_dataflash(path, with_sim: bool) -> str:
    """A SITL DataFlash log flying north: POS at 10 Hz, GPS at 5 Hz, SIM (the truth, 2 m
    below the EKF's altitude) beside each POS, system id 7."""
    lines = [DF_FORMATS, "FMT, 133, 31, POS, QLLf, TimeUS,Lat,Lng,Alt\n",
             "FMT, 134, 45, SIM, QccCfLLffff, TimeUS,Roll,Pitch,Yaw,Alt,Lat,Lng,Q1,Q2,Q3,Q4\n",
             "FMT, 135, 31, PARM, QNf, TimeUS,Name,Value\n", "PARM, 1000, SYSID_THISMAV, 7\n"]
    for i in range(50):
        t_us = 10_000_000 + i * 100_000
        lat = position_north(i * 0.1)[0]
        if i % 2 == 0:
            lines.append(_gps_line(t_us - 1000, 3, lat))
        lines.append(f"POS, {t_us}, {lat:.7f}, {LON0:.7f}, {ALT0:.2f}\n")
        if with_sim:
            lines.append(f"SIM, {t_us}, 0, 0, 0, {ALT0 - 2.0:.2f}, {lat:.7f}, {LON0:.7f}, 1, 0, 0, 0\n")
    path.write_text("".join(lines))
    return str(path)


def test_sitl_truth_from_simstate_on_the_replay_time_base(tmp_path):
    """An ArduPilot SITL tlog carries its truth in SIMSTATE, sent right after ATTITUDE and
    recorded late when the link stalls, like every message: on the ATTITUDE's time it lands
    on the time the replay gives the positions. A SITL DataFlash log carries it in SIM, on
    the autopilot's own clock, which the replay places on UTC as it does the positions."""
    from monitor.errors import InputError
    from monitor.sim import read_truth

    log, rec = Tlog(tmp_path / "sitl.tlog"), 0.0
    for k in range(200):
        boot = 10.0 + 0.25 * k
        lat = LAT0 + 20.0 * boot / M_PER_DEG_LAT  # north at 20 m/s
        stalled = k % 40 >= 30  # the link stalls, then delivers the queue at once
        rec = max(rec + 0.0005, BOOT_UNIX + (10.0 + 0.25 * (k - k % 40 + 40) if stalled else boot))
        if k % 4 == 0:
            log.add(rec, 1, 1, heartbeat(kind=mavlink2.MAV_TYPE_FIXED_WING))
        log.add(rec, 1, 1, gpi(boot, lat, LON0, ALT0, vn=20.0))
        log.add(rec, 1, 1, attitude(boot))
        log.add(rec, 1, 1, mavlink2.MAVLink_simstate_message(
            0, 0, 0, 0, 0, 0, 0, 0, 0, int(round(lat * 1e7)), int(round(LON0 * 1e7))))
    path = log.write()
    samples, _ = read_all(path)
    (truth,) = read_truth(path)
    t = np.array([s.t_s for s in samples])
    lat = np.array([s.lat_deg for s in samples])
    gap_m = np.abs(np.interp(t, truth.t_unix_s, truth.lat_deg) - lat) * M_PER_DEG_LAT
    assert len(samples) == len(truth) == 200 and gap_m.max() < 0.05, gap_m.max()
    assert np.allclose(truth.alt_m, ALT0) and truth.system_id == 1
    with pytest.raises(InputError, match="no SIMSTATE"):
        read_truth(Tlog(tmp_path / "plain.tlog").write())
    (df_truth,) = read_truth(_sitl_dataflash(tmp_path / "sitl.log", with_sim=True))
    df_samples = list(DataFlashSource().read(str(tmp_path / "sitl.log"), {}))
    t = np.array([s.t_s for s in df_samples])
    lat = np.array([s.lat_deg for s in df_samples])
    gap_m = np.abs(np.interp(t, df_truth.t_unix_s, df_truth.lat_deg) - lat) * M_PER_DEG_LAT
    assert len(df_truth) == 50 and gap_m.max() < 0.05, gap_m.max()
    assert np.allclose(df_truth.alt_m, ALT0 - 2.0) and df_truth.system_id == 7
    with pytest.raises(InputError, match="no SIM rows"):
        read_truth(_sitl_dataflash(tmp_path / "plain.log", with_sim=False))
    from monitor.evaluate_states import evaluate_database

    (tmp_path / "any.db").write_bytes(b"")
    with pytest.raises(InputError, match="no flight states"):  # positions only: no states to score
        evaluate_database(str(tmp_path / "any.db"), path, 0.0)
