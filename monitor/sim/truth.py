"""The truth sidecar: what each vehicle really did at every position message.

In: a vehicle's true path (``KinTrack``), the GLOBAL_POSITION_INT stream that was
scheduled, and the home frame. Out: a ``TruthTrack`` (one row per scheduled
GLOBAL_POSITION_INT, whether the link delivered it or not), and its CSV form
(``write_truth_csv`` / ``read_truth``). ``simstate_truth`` and ``sim_log_truth`` read the
truth of another simulator: what an ArduPilot SITL tlog (SIMSTATE) or DataFlash log (SIM)
carries.

``state`` is the commanded segment's flight state; ``seg_index`` counts segments from 0,
``seg_t_s`` is the time since the segment began and ``seg_turned_deg`` the course turned
since then (absolute), so scorers can leave out the seconds after a change of state
(``spec.SETTLE_S`` covers the slowest lag). ``sent`` is 1 where the message was sent
intact, 2 where it was sent with a bad field or without a fix, 0 where it was lost.
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass

import numpy as np

from ..errors import InputError, LogFormatError
from ..geo import LocalFrame
from ..messages import FLIGHT_STATES
from .kinematics import KinTrack

CSV_COLUMNS = ("system_id", "vehicle_type", "t_unix_s", "lat_deg", "lon_deg", "alt_m",
               "e_m", "n_m", "u_m", "ve_m_s", "vn_m_s", "vu_m_s",
               "state", "seg_index", "seg_t_s", "seg_turned_deg", "sent")
_FORMATS = {"t_unix_s": "{:.6f}", "lat_deg": "{:.9f}", "lon_deg": "{:.9f}", "alt_m": "{:.4f}",
            "e_m": "{:.4f}", "n_m": "{:.4f}", "u_m": "{:.4f}", "ve_m_s": "{:.4f}",
            "vn_m_s": "{:.4f}", "vu_m_s": "{:.4f}", "seg_t_s": "{:.3f}",
            "seg_turned_deg": "{:.3f}"}


@dataclass(frozen=True, eq=False)
class TruthTrack:
    """Per vehicle, one row per GLOBAL_POSITION_INT scheduled (at ``rate_hz``)."""

    system_id: int
    vehicle_type: str
    t_unix_s: np.ndarray
    lat_deg: np.ndarray
    lon_deg: np.ndarray
    alt_m: np.ndarray          # AMSL
    e_m: np.ndarray            # true ENU about home
    n_m: np.ndarray
    u_m: np.ndarray
    ve_m_s: np.ndarray
    vn_m_s: np.ndarray
    vu_m_s: np.ndarray
    state: np.ndarray          # str array of FLIGHT_STATES
    seg_index: np.ndarray
    seg_t_s: np.ndarray
    seg_turned_deg: np.ndarray
    sent: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.t_unix_s)


def make_truth(system_id: int, vehicle_type: str, track: KinTrack, t_s: np.ndarray,
               sent: np.ndarray, frame: LocalFrame, start_unix_s: float) -> TruthTrack:
    """Sample the true path at the scheduled position-message times ``t_s``."""
    interp = lambda a: np.interp(t_s, track.t_s, a)  # noqa: E731
    e, n, u = interp(track.e_m), interp(track.n_m), interp(track.u_m)
    lat, lon, alt = frame.to_geodetic(e, n, u)
    step = np.clip(np.searchsorted(track.t_s, t_s, side="right") - 1, 0, len(track.t_s) - 1)
    seg = track.seg_index[step]
    first_step = np.searchsorted(track.t_s, track.seg_start_s - 1e-9)
    seg_t = t_s - track.seg_start_s[seg]
    turned = np.degrees(np.abs(interp(track.course_rad) - track.course_rad[first_step[seg]]))
    states = np.array(FLIGHT_STATES)[track.state_code[step]]
    return TruthTrack(
        system_id=system_id, vehicle_type=vehicle_type, t_unix_s=start_unix_s + t_s,
        lat_deg=lat, lon_deg=lon, alt_m=alt, e_m=e, n_m=n, u_m=u,
        ve_m_s=interp(track.ve_m_s), vn_m_s=interp(track.vn_m_s), vu_m_s=interp(track.vu_m_s),
        state=states, seg_index=seg.astype(np.int64), seg_t_s=seg_t, seg_turned_deg=turned,
        sent=sent.astype(np.int8))


def truth_path(path: str) -> str:
    return path if path.endswith(".truth.csv") else path + ".truth.csv"


def write_truth_csv(path: str, truths: list[TruthTrack]) -> None:
    """Write every vehicle's rows (vehicle by vehicle, in time order) to ``path``."""
    with open(path, "w", newline="") as f:
        f.write(",".join(CSV_COLUMNS) + "\n")
        for tr in truths:
            cols = []
            for name in CSV_COLUMNS:
                if name == "system_id":
                    cols.append([str(tr.system_id)] * len(tr))
                elif name == "vehicle_type":
                    cols.append([tr.vehicle_type] * len(tr))
                elif name == "sent":
                    values = tr.sent if tr.sent is not None else np.ones(len(tr), np.int8)
                    cols.append([str(v) for v in values.tolist()])
                elif name in _FORMATS:
                    fmt = _FORMATS[name].format
                    cols.append([fmt(v) for v in getattr(tr, name).tolist()])
                else:
                    cols.append([str(v) for v in getattr(tr, name).tolist()])
            f.writelines(",".join(row) + "\n" for row in zip(*cols))


def write_track_csv(path: str, truths: list[TruthTrack], noise_m: float = 0.002, seed: int = 0) -> int:
    """The true paths as a motion-capture track (``sysid, time_s, x, y, z``: seconds from the
    first row, east/north/up metres about home, white noise of ``noise_m`` per axis), the
    shape ``monitor.sources.csvtrack`` reads; the number of rows."""
    rng = np.random.default_rng(seed)
    t0 = min(float(tr.t_unix_s[0]) for tr in truths if len(tr))
    rows = []
    for tr in truths:
        xyz = np.stack([tr.e_m, tr.n_m, tr.u_m], axis=1) + rng.normal(0.0, noise_m, (len(tr), 3))
        rows += [(tr.system_id, t - t0, *p) for t, p in zip(tr.t_unix_s.tolist(), xyz.tolist())]
    rows.sort(key=lambda r: (r[1], r[0]))
    with open(path, "w", newline="") as f:
        f.write("sysid,time_s,x,y,z\n")
        f.writelines("%d,%.4f,%.4f,%.4f,%.4f\n" % r for r in rows)
    return len(rows)


def read_truth(path: str) -> list[TruthTrack]:
    """Read a truth sidecar back (give the ``.truth.csv`` or the log's path); a log without
    one is read for ArduPilot SITL's own truth (``simstate_truth`` from a tlog,
    ``sim_log_truth`` from a DataFlash log)."""
    p = truth_path(path)
    if not os.path.exists(p):
        if path != p and os.path.isfile(path):
            from ..sources.dataflash import DataFlashSource

            with open(path, "rb") as f:
                head = f.read(64)
            return sim_log_truth(path) if DataFlashSource.sniff(head) else simstate_truth(path)
        raise InputError(f"no truth file {p}")
    with open(p, newline="") as f:
        reader = csv.reader(f)
        try:
            header = next(reader)
        except StopIteration:
            raise LogFormatError(f"{p}: empty truth file") from None
        missing = [c for c in CSV_COLUMNS[:-1] if c not in header]
        if missing:
            raise LogFormatError(f"{p}: not a truth file (missing {', '.join(missing)})")
        rows = list(reader)
    idx = {name: header.index(name) for name in header}
    by_vehicle: dict[int, list[list[str]]] = {}
    for row in rows:
        by_vehicle.setdefault(int(row[idx["system_id"]]), []).append(row)
    out = []
    float_cols = ("t_unix_s", "lat_deg", "lon_deg", "alt_m", "e_m", "n_m", "u_m",
                  "ve_m_s", "vn_m_s", "vu_m_s", "seg_t_s", "seg_turned_deg")
    for sid, vrows in by_vehicle.items():
        cols = list(zip(*vrows))
        get = lambda name: cols[idx[name]]  # noqa: E731
        kw = {name: np.array(get(name), dtype=float) for name in float_cols}
        out.append(TruthTrack(
            system_id=sid, vehicle_type=vrows[0][idx["vehicle_type"]],
            state=np.array(get("state")), seg_index=np.array(get("seg_index"), dtype=np.int64),
            sent=(np.array(get("sent"), dtype=np.int8) if "sent" in idx else None), **kw))
    return out


def simstate_truth(path: str) -> list[TruthTrack]:
    """The truth an ArduPilot SITL tlog carries: its SIMSTATE messages, the simulator's own
    position of each vehicle (latitude and longitude; the altitude, which SIMSTATE lacks,
    from the vehicle's GLOBAL_POSITION_INT).

    SIMSTATE has no clock of its own, and a ground station records a message when it
    arrives, late by whatever held up its burst (in a SITL log half a second and more).
    ArduPilot sends it in the ATTITUDE's stream, right after it: each SIMSTATE takes the
    time of the ATTITUDE recorded just before it, placed as the replay places every
    message (``monitor.sources.timebase.align``). The flight state is not known (``""``).
    """
    from pymavlink import mavutil

    from ..sources.timebase import align

    try:
        log = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror})") from e
    attitudes: dict[int, list] = {}  # (record time, vehicle time)
    positions: dict[int, list] = {}  # (record time, vehicle time, altitude)
    sim: dict[int, list] = {}  # (index of the ATTITUDE before it, lat, lon)
    unmatched: set[int] = set()  # systems whose newest ATTITUDE no SIMSTATE has taken yet
    while (msg := log.recv_match(type=["SIMSTATE", "ATTITUDE", "GLOBAL_POSITION_INT"],
                                 blocking=False)) is not None:
        sid, kind = msg.get_srcSystem(), msg.get_type()
        if kind == "SIMSTATE":
            if sid in unmatched:
                unmatched.discard(sid)
                sim.setdefault(sid, []).append((len(attitudes[sid]) - 1, msg.lat * 1e-7, msg.lng * 1e-7))
        elif kind == "ATTITUDE":
            attitudes.setdefault(sid, []).append((msg._timestamp, msg.time_boot_ms * 1e-3))
            unmatched.add(sid)
        else:
            positions.setdefault(sid, []).append((msg._timestamp, msg.time_boot_ms * 1e-3, msg.alt * 1e-3))
    log.close()

    out = []
    for sid in sorted(sim):
        if len(sim[sid]) < 2 or len(positions.get(sid, ())) < 2:
            continue
        ss, att, gp = np.array(sim[sid]), np.array(attitudes[sid]), np.array(positions[sid])
        t = align(att[:, 0], att[:, 1])[0][ss[:, 0].astype(int)]
        gp_t = align(gp[:, 0], gp[:, 1])[0]
        by_time = np.argsort(gp_t, kind="stable")
        track = _path_truth(sid, t, ss[:, 1], ss[:, 2], np.interp(t, gp_t[by_time], gp[by_time, 2]))
        if track is not None:
            out.append(track)
    if not out:
        raise InputError(f"{path}: no truth sidecar ({truth_path(path)}) and no SIMSTATE after an ATTITUDE")
    return out


def sim_log_truth(path: str) -> list[TruthTrack]:
    """The truth an ArduPilot SITL DataFlash log carries: its ``SIM`` rows, stamped by the
    autopilot's own clock (``TimeUS``) and placed on UTC as the log's positions are
    (``DataFlashSource.sim_truth``). The flight state is not known (``""``)."""
    from ..sources.dataflash import DataFlashSource

    track = _path_truth(*DataFlashSource().sim_truth(path))
    if track is None:
        raise InputError(f"{path}: no truth sidecar ({truth_path(path)}) and no SIM rows")
    return [track]


def _path_truth(sid: int, t, lat, lon, alt) -> TruthTrack | None:
    """A truth of positions only, in time order with the first of each time kept:
    velocities by differences, no flight state. None for fewer than two times."""
    order = np.argsort(t, kind="stable")
    t, lat, lon, alt = t[order], lat[order], lon[order], alt[order]
    keep = np.concatenate([[True], np.diff(t) > 0]) if len(t) else np.zeros(0, bool)
    if keep.sum() < 2:
        return None
    t, lat, lon, alt = t[keep], lat[keep], lon[keep], alt[keep]
    frame = LocalFrame(float(lat[0]), float(lon[0]), float(alt[0]))
    e, n, u = frame.to_enu(lat, lon, alt)
    ve, vn, vu = (np.gradient(a, t) for a in (e, n, u))
    k = len(t)
    return TruthTrack(sid, "", t, lat, lon, alt, e, n, u, ve, vn, vu, np.array([""] * k),
                      np.zeros(k, np.int64), np.zeros(k), np.zeros(k), np.ones(k, np.int8))
