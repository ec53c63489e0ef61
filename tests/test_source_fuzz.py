"""Fuzzing the log readers: damaged or random bytes give samples and/or one LogFormatError,
never any other exception (Hypothesis)."""

from __future__ import annotations

import math
import shutil
import tempfile
from pathlib import Path

from hypothesis import given, settings, strategies as st

from monitor.errors import InputError
from monitor.sim import SimSpec, write_tlog
from monitor.sources import open_log

from .conftest import SHARED_DATA

_DIR = Path(tempfile.mkdtemp(prefix="uavmon-fuzz-"))
_TLOG = _DIR / "seed.tlog"
write_tlog(str(_TLOG), SimSpec(vehicles=2, seed=13, duration_s=8.0, rate_hz=5.0))
SEEDS = {"tlog": _TLOG.read_bytes(),
         "csv": ("sysid,time_s,x,y,z,vx,vy,vz\n" + "".join(
             f"{1 + k % 2},{0.1 * k:.1f},{k * 0.3:.2f},{k * 0.1:.2f},1.5,3,1,0\n" for k in range(80))).encode()}
for name in ("px4_sitl_events.ulg", "ardupilot_sitl_plane.bin"):
    if (SHARED_DATA / name).is_file():
        SEEDS[name] = (SHARED_DATA / name).read_bytes()


def _read_all(data: bytes) -> int:
    path = _DIR / "case.bin"
    path.write_bytes(data)
    report: dict[str, int] = {}
    n = 0
    try:
        _, source = open_log(str(path))
        for s in source.read(str(path), report):
            assert math.isfinite(s.t_s) and -90 <= s.lat_deg <= 90 and -180 <= s.lon_deg <= 180
            n += 1
    except InputError as e:  # LogFormatError and friends: one line
        assert "\n" not in str(e)
    return n


@st.composite
def damaged(draw):
    base = SEEDS[draw(st.sampled_from(sorted(SEEDS)))]
    data = bytearray(base)
    for _ in range(draw(st.integers(0, 8))):
        i = draw(st.integers(0, len(data) - 1))
        data[i] = draw(st.integers(0, 255))
    if draw(st.booleans()):
        cut = draw(st.integers(0, len(data)))
        data = data[:cut]
    if draw(st.booleans()):
        at = draw(st.integers(0, len(data)))
        data[at:at] = draw(st.binary(max_size=64))
    return bytes(data)


@settings(max_examples=60)
@given(damaged())
def test_damaged_logs_never_crash_the_readers(data):
    _read_all(data)


@settings(max_examples=60)
@given(st.binary(max_size=4096))
def test_random_bytes_never_crash_the_readers(data):
    assert _read_all(data) == 0 or len(data) > 0


def teardown_module(module):
    shutil.rmtree(_DIR, ignore_errors=True)
