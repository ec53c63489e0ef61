"""The three logs real autopilots wrote (``../shared/data``): read, placed, stored.

Skipped, saying why, where that folder is absent.
"""

from __future__ import annotations

import datetime as dt
import math
from pathlib import Path

import numpy as np
import pytest

from monitor.errors import LogFormatError
from monitor.sources import open_log
from monitor.store import HistoryStore

DATA = Path(__file__).resolve().parents[1] / ".." / "shared" / "data"

# name → (source, expected UTC date, (lat, lon) near, minimum samples, ends truncated)
LOGS = {
    "px4_vtol_hop_real.ulg": ("ulog", dt.date(2021, 4, 21), (63.417, 10.408), 30, False),
    "px4_sitl_events.ulg": ("ulog", dt.date(2024, 3, 18), (47.398, 8.546), 100, False),
    "ardupilot_sitl_plane.bin": ("dataflash", dt.date(2017, 10, 29), (-35.363, 149.165), 20, True),
}


def _path(name: str) -> Path:
    path = DATA / name
    if not path.exists():
        pytest.skip(f"{path} absent: the shared real-log folder is not beside this clone")
    return path


def _read(path: Path) -> tuple[str, list, dict, str]:
    name, source = open_log(str(path))
    report: dict[str, int] = {}
    samples = []
    damage = ""
    try:
        for s in source.read(str(path), report):
            samples.append(s)
    except LogFormatError as e:
        damage = str(e)
    return name, samples, report, damage


@pytest.mark.parametrize("log", sorted(LOGS))
def test_real_log_reads_in_time_order_on_the_calendar(log):
    kind, date, (lat, lon), minimum, truncated = LOGS[log]
    name, samples, report, damage = _read(_path(log))
    assert name == kind
    assert len(samples) >= minimum
    t = np.array([s.t_s for s in samples])
    assert np.all(np.diff(t) > 0)
    assert dt.datetime.fromtimestamp(t[0], dt.timezone.utc).date() == date
    assert all(abs(s.lat_deg - lat) < 0.01 and abs(s.lon_deg - lon) < 0.01 for s in samples)
    assert all(math.isfinite(s.alt_m) for s in samples)
    assert all(math.isfinite(s.roll_rad) for s in samples[1:])
    assert sum(math.isfinite(s.vn_m_s) for s in samples) >= 0.9 * len(samples)
    assert all(math.isfinite(s.time_boot_s) for s in samples)
    if truncated:
        # The DataFlash file is the first 64 KiB of a longer log: it ends inside a message.
        assert "truncated" in damage and "\n" not in damage
    else:
        assert damage == ""


def test_a_real_ulog_cut_short_keeps_what_was_read(tmp_path):
    data = _path("px4_sitl_events.ulg").read_bytes()
    cut = tmp_path / "cut.ulg"
    cut.write_bytes(data[: len(data) // 2 + 5])
    name, samples, _, damage = _read(cut)
    assert name == "ulog" and "truncated ULog" in damage
    assert 10 <= len(samples) < 109


def test_a_real_dataflash_log_cut_shorter(tmp_path):
    data = _path("ardupilot_sitl_plane.bin").read_bytes()
    cut = tmp_path / "cut.bin"
    cut.write_bytes(data[: len(data) // 2 + 7])
    name, samples, _, damage = _read(cut)
    assert name == "dataflash" and "truncated DataFlash" in damage
    assert 1 <= len(samples) < 23  # the first half is mostly parameters


@pytest.mark.parametrize("log", sorted(LOGS))
def test_real_log_into_the_history_store(log, tmp_path):
    name, samples, report, _ = _read(_path(log))
    with HistoryStore(str(tmp_path / "h.db")) as store:
        flight = store.open_flight(samples[0].vehicle_id, name, samples[0].t_s, log_path=log)
        for s in samples:
            store.add_telemetry(flight, s)
        store.set_summary(flight, report)
        store.end_flight(flight, samples[-1].t_s)
        [row] = store.flights()
        assert row["samples"] == len(samples)
        assert store.summary(flight) == report


def test_garbage_inside_a_real_dataflash_log_is_skipped_and_counted(tmp_path):
    data = _path("ardupilot_sitl_plane.bin").read_bytes()
    bad = tmp_path / "garbage.bin"
    bad.write_bytes(data[:50_000] + b"\x00" * 100 + data[50_000:])
    name, samples, report, damage = _read(bad)
    assert name == "dataflash" and report["bad_record"] == 1
    assert len(samples) >= 20 and "truncated" in damage


@pytest.mark.parametrize("topic, field", [(b"vehicle_local_position:", b"float vz;"),
                                          (b"vehicle_global_position:", b"double lat;")])
def test_a_real_ulog_with_a_field_renamed_by_damage_still_reads(topic, field, tmp_path):
    """One byte of a format definition damaged (found by the fuzz test): a field the reader
    needs is missing from its topic. Without ``vz`` the local position gives no vertical
    velocity; without ``lat`` the global position is dropped, counted as ``damaged_topic``,
    and the GPS topic places the vehicle, at its own rate."""
    data = bytearray(_path("px4_sitl_events.ulg").read_bytes())
    at = data.find(field, data.find(b"F" + topic))
    data[at + len(field) - 3] = 0  # "float vz;" -> "float v\0;", as the fuzz test had it
    damaged = tmp_path / "renamed.ulg"
    damaged.write_bytes(bytes(data))
    name, samples, report, damage = _read(damaged)
    _, whole, _, _ = _read(_path("px4_sitl_events.ulg"))
    assert name == "ulog" and damage == "", report
    if field == b"float vz;":
        assert len(samples) == len(whole) and "damaged_topic" not in report
    else:
        assert report["damaged_topic"] == 1 and len(samples) > len(whole)
