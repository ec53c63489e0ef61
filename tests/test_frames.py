from hypothesis import given, strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from monitor.frames import crc_ok, heartbeat_identity, split_frames


class _Buf:
    def __init__(self):
        self.data = b""

    def write(self, b):
        self.data += b


def _packed(sysid=3, comp=1):
    buf = _Buf()
    mav = mavlink2.MAVLink(buf, srcSystem=sysid, srcComponent=comp)
    mav.heartbeat_send(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4, 0, 0, 4)
    mav.global_position_int_send(1000, 473977420, 85455940, 500000, 12000, 100, 0, 0, 9000)
    return buf.data


def test_splits_frames_and_reads_headers():
    frames, tail, garbage = split_frames(_packed())
    assert [f.message_id for f in frames] == [0, 33]
    assert {(f.system_id, f.component_id) for f in frames} == {(3, 1)}
    assert tail == b"" and garbage == 0
    assert heartbeat_identity(frames[0]) == (mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4)
    assert all(crc_ok(f) for f in frames)


def test_garbage_skipped_and_tail_kept():
    packed = _packed()
    frames, tail, garbage = split_frames(b"\x00\x11junk" + packed + packed[:7])
    assert len(frames) == 2 and garbage == 6 and tail == packed[:7]
    frames2, tail2, _ = split_frames(tail + packed[7:])
    assert len(frames2) == 2 and tail2 == b""


def test_bad_crc_detected():
    frames, _, _ = split_frames(_packed())
    bad = bytearray(frames[1].data)
    bad[12] ^= 0xFF
    (frame,), _, _ = split_frames(bytes(bad))
    assert not crc_ok(frame)


@given(st.binary(max_size=600))
def test_never_raises_on_noise(data):
    frames, tail, garbage = split_frames(data)
    assert garbage + sum(len(f.data) for f in frames) + len(tail) == len(data)
