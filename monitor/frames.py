"""MAVLink frame boundaries and headers, read without decoding payloads.

In: raw bytes from a link (a UDP datagram, a TCP or serial read). Out: one ``Frame`` per
complete MAVLink 1 or 2 frame (system, component and message ids, the frame's bytes), the
incomplete tail to keep for the next read, and the count of garbage bytes skipped.

The ingest uses it before MAVSDK sees anything, to keep the allow-list, bound how many
system ids are tracked and notice two sources claiming one id. CRCs are left to MAVSDK's
parser except for the first frame of a new system id (``crc_ok``), so that line noise
cannot make up vehicles.
"""

from __future__ import annotations

from dataclasses import dataclass

STX_V1 = 0xFE
STX_V2 = 0xFD
_SIGNED = 0x01


@dataclass(frozen=True, slots=True)
class Frame:
    system_id: int
    component_id: int
    message_id: int
    data: bytes

    @property
    def payload(self) -> bytes:
        if self.data[0] == STX_V2:
            return self.data[10:10 + self.data[1]]
        return self.data[6:6 + self.data[1]]


def split_frames(buf: bytes) -> tuple[list[Frame], bytes, int]:
    """Complete frames of ``buf``, the incomplete tail, and garbage bytes skipped."""
    frames: list[Frame] = []
    i, n, garbage = 0, len(buf), 0
    while i < n:
        stx = buf[i]
        if stx == STX_V2:
            if i + 10 > n:
                break
            size = 12 + buf[i + 1] + (13 if buf[i + 2] & _SIGNED else 0)
            if i + size > n:
                break
            msgid = buf[i + 7] | (buf[i + 8] << 8) | (buf[i + 9] << 16)
            frames.append(Frame(buf[i + 5], buf[i + 6], msgid, bytes(buf[i:i + size])))
            i += size
        elif stx == STX_V1:
            if i + 6 > n:
                break
            size = 8 + buf[i + 1]
            if i + size > n:
                break
            frames.append(Frame(buf[i + 3], buf[i + 4], buf[i + 5], bytes(buf[i:i + size])))
            i += size
        else:
            i += 1
            garbage += 1
    return frames, bytes(buf[i:]), garbage


def crc_ok(frame: Frame) -> bool:
    """Whether ``frame``'s X.25 checksum (with the message's CRC_EXTRA) is right."""
    from pymavlink.dialects.v20 import common as mavlink2
    from pymavlink.generator.mavcrc import x25crc

    msg_cls = mavlink2.mavlink_map.get(frame.message_id)
    if msg_cls is None:
        return False
    d = frame.data
    end = (10 if d[0] == STX_V2 else 6) + d[1]
    crc = x25crc(d[1:end])
    crc.accumulate(bytes([msg_cls.crc_extra]))
    return crc.crc == (d[end] | (d[end + 1] << 8))


def heartbeat_identity(frame: Frame) -> tuple[int, int]:
    """(MAV_TYPE, MAV_AUTOPILOT) of a HEARTBEAT frame (MAVLink 2 trims trailing zeros)."""
    p = frame.payload + bytes(9)
    return p[4], p[5]
