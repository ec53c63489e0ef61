"""One vehicle's numeric pipeline: preprocess → state → predict → envelope → geofence.

In: ``TelemetrySample`` (range-checked by ``monitor.convert``). Out: a ``StepResult`` per
accepted update: the cleaned sample, the recognised state, the prediction with its
calibrated envelope (geodetic, for the bus and the database), the local-frame path, and
the alerts raised, updated or cleared. Synchronous and free of I/O, so ``run``, ``replay``,
training and evaluation all execute exactly the same code.

A stage that raises on one vehicle's data is counted (``stage_error:<stage>``) and that
vehicle's window restarts; it never stops the service or the other vehicles.
"""

from __future__ import annotations

import collections
import logging
import math
import time
from dataclasses import dataclass

import numpy as np

from . import registry
from .config import Config
from .envelope import UNBIASED_F_BOUNDS, UNBIASED_SIGMA_M, Envelope, FleetFactor
from .errors import MonitorError, TelemetryRejected
from .geo import LocalFrame
from .jit import compiled
from .messages import Alert, Prediction, StateEstimate, TelemetrySample
from .preprocess import StreamingPreprocessor
from .protocols import PredictedPath
from .track import COL, Track

log = logging.getLogger("uavmon.pipeline")

#: Rows a track needs before the predictors are asked anything.
MIN_ROWS = 3
TRACK_CAPACITY = 600
(_T, _E, _N, _U, _VE, _VN, _VU, _ROLL, _PITCH, _YAW, _PRESS, _GX, _GY, _GZ, _AX, _AY, _AZ) = (
    COL[c] for c in ("t_s", "e_m", "n_m", "u_m", "ve_m_s", "vn_m_s", "vu_m_s", "roll_rad",
                     "pitch_rad", "yaw_rad", "press_hpa", "gyro_x_rad_s", "gyro_y_rad_s",
                     "gyro_z_rad_s", "acc_x_m_s2", "acc_y_m_s2", "acc_z_m_s2"))


@dataclass(frozen=True, slots=True)
class StepResult:
    clean: TelemetrySample
    state: StateEstimate
    prediction: Prediction | None
    path: PredictedPath | None
    radii_m: np.ndarray | None
    alerts: tuple[Alert, ...]


def fleet_factor(cfg: Config) -> FleetFactor | None:
    """The fleet factor a worker's pipelines share, or None when the config turns it off."""
    return FleetFactor() if cfg.pipeline.fleet_factor else None


class VehiclePipeline:
    """All per-vehicle state of the numeric core. ``process`` one sample at a time."""

    def __init__(self, vehicle_id: int, cfg: Config, fences: list | None = None,
                 position_sigma_m: float | None = None, fleet: FleetFactor | None = None):
        """``position_sigma_m``: the hidden error of the positions when they are not a GNSS
        receiver's (the envelope's floor and online bounds, see ``monitor.envelope``);
        ``fleet``: the envelope's factor shared with the other vehicles (``FleetFactor``)."""
        p = cfg.pipeline
        self.vehicle_id = vehicle_id
        self.cfg = cfg
        self.track = Track(TRACK_CAPACITY)
        self.frame: LocalFrame | None = None
        self.preprocessor = StreamingPreprocessor(**p.options.get("preprocess", {}))
        self.classifier = registry.create("uavmon.classifiers", p.classifier, p.options.get(p.classifier))
        self.predictor = registry.create("uavmon.predictors", p.predictor, p.options.get(p.predictor))
        self.model_name = getattr(self.predictor, "name", p.predictor)
        hidden: dict = {}
        if position_sigma_m is not None:
            hidden["gnss_sigma_m"] = float(position_sigma_m)
            if position_sigma_m <= UNBIASED_SIGMA_M:
                hidden["f_bounds"] = UNBIASED_F_BOUNDS
        self.envelope = Envelope.load(self.model_name, p.probability, fleet=fleet, **hidden)
        self.horizons_s = np.asarray(p.horizons_s, dtype=float)
        self.fences = list(fences or [])
        self._geofence = None
        self.counts: collections.Counter = collections.Counter()

    @property
    def summary(self) -> dict[str, int]:
        """What was rejected, repaired or failed so far, by reason (the flight's summary)."""
        out = dict(self.counts)
        for k, v in getattr(self.preprocessor, "counts", {}).items():
            out[k] = out.get(k, 0) + int(v)
        return out

    def _geofence_monitor(self):
        g = self.cfg.geofence
        limits = math.isfinite(g.min_alt_m) or math.isfinite(g.max_alt_m)
        if self._geofence is None and (self.fences or limits):
            from alerts.rules import GeofenceMonitor

            self._geofence = GeofenceMonitor(self.vehicle_id, self.fences, self.cfg.alerts, self.cfg.geofence)
        return self._geofence

    def _preprocess(self, sample: TelemetrySample) -> bool:
        """Into the track; whether the track has a new row and enough of them."""
        if self.frame is None:
            self.frame = LocalFrame(sample.lat_deg, sample.lon_deg, sample.alt_m)
        try:
            added = self.preprocessor.update(sample, self.frame, self.track)
        except TelemetryRejected:
            return False  # counted by the preprocessor itself
        return bool(added) and len(self.track) >= MIN_ROWS

    def ingest(self, sample: TelemetrySample) -> TelemetrySample | None:
        """Preprocessing only (a backlogged update, see ``service.coalesce_backlog``): the
        cleaned sample, or None. The next ``process`` classifies and predicts on a track
        that holds this row too."""
        if not self._preprocess(sample):
            return None
        return self._clean_sample(self.track.data[-1], sample)

    def process(self, sample: TelemetrySample) -> StepResult | None:
        """The update's result, or None when preprocessing took no new row or a stage
        failed (counted, window restarted); a ``MonitorError`` is raised."""
        (out,) = process_batch([(self, sample)])
        if isinstance(out, Exception):
            raise out
        return out

    def _failed(self, e: Exception) -> None:
        """A stage raised on this vehicle's numbers: counted, its window restarted."""
        key = f"stage_error:{type(e).__name__}"
        self.counts[key] += 1
        if self.counts[key] == 1:
            log.error("vehicle %d: pipeline stage failed; window restarted", self.vehicle_id, exc_info=e)
        self.track.reset()

    def _prediction(self, t: float, state_name: str, path: PredictedPath, radii: np.ndarray,
                    normals: np.ndarray) -> Prediction:
        """The Prediction message: geodetic centres and radii rounded (lat/lon 8 decimals,
        altitude and radii 2, normals 4) as ``np.round`` does."""
        f = self.frame
        geo, rounded_normals = _rounded_geodetic(np.asarray(path.centres_enu_m, dtype=float), radii, normals,
                                                 f.lat0_deg, f.lon0_deg, f.alt0_m, *f.radii_m)
        lat_l, lon_l, alt_l, radii_l = geo.tolist()
        return Prediction(
            vehicle_id=self.vehicle_id, t_s=t, model=self.model_name, state=state_name,
            horizons_s=tuple(np.asarray(path.horizons_s, dtype=float).tolist()),
            lat_deg=tuple(lat_l), lon_deg=tuple(lon_l), alt_m=tuple(alt_l), radii_m=tuple(radii_l),
            normals_enu=tuple(map(tuple, rounded_normals.tolist())),
            probability=self.cfg.pipeline.probability,
        )

    def _clean_sample(self, row: np.ndarray, raw: TelemetrySample) -> TelemetrySample:
        v = row.tolist()
        return TelemetrySample(
            self.vehicle_id, v[_T], *self.frame.point_to_geodetic(v[_E], v[_N], v[_U]),
            v[_VN], v[_VE], -v[_VU], v[_ROLL], v[_PITCH], v[_YAW], v[_PRESS],
            v[_GX], v[_GY], v[_GZ], v[_AX], v[_AY], v[_AZ],
            raw.time_boot_s, raw.received_t_s,
        )


class _Step:
    """One vehicle's update on its way through ``process_batch``."""

    __slots__ = ("pipe", "sample", "row", "t", "clean", "state", "path", "radii", "normals", "prediction",
                 "alerts")

    def __init__(self, pipe: VehiclePipeline, sample: TelemetrySample):
        self.pipe, self.sample = pipe, sample
        self.row = pipe.track.data[-1]
        self.t = float(self.row[_T])
        self.alerts: tuple[Alert, ...] = ()


def _clean(st: _Step) -> None:
    st.clean = st.pipe._clean_sample(st.row, st.sample)


def _classify(st: _Step) -> None:
    name, confidence = st.pipe.classifier.classify(st.pipe.track)
    st.state = StateEstimate(st.pipe.vehicle_id, st.t, name, float(confidence))


def _predict(st: _Step) -> None:
    p = st.pipe
    st.path = p.predictor.predict(p.track, st.state.state, p.horizons_s)


def _envelope(st: _Step) -> None:
    p = st.pipe
    st.radii = np.asarray(p.envelope.radii(st.path, st.state.state, p.track, st.state.confidence), dtype=float)
    st.normals = np.asarray(p.envelope.normals(p.track, st.path), dtype=float)


def _message(st: _Step) -> None:
    st.prediction = st.pipe._prediction(st.t, st.state.state, st.path, st.radii, st.normals)


def _fences(st: _Step) -> None:
    gm = st.pipe._geofence_monitor()
    if gm is not None:
        st.alerts = tuple(gm.update(st.t, st.pipe.frame, st.row[1:4].copy(), st.path, st.radii, st.clean))


_STAGES = (_clean, _classify, _predict, _envelope, _message, _fences)


def process_batch(updates: list[tuple[VehiclePipeline, TelemetrySample]]) -> list:
    """``VehiclePipeline.process`` of several vehicles' updates (one per pipeline), stage by stage
    across them: each stage's code and models stay in the CPU's caches for the whole batch
    instead of being fetched again for every vehicle (``uavmon bench predictor --pipeline
    --fleet N --batch B`` measures it).
    Returns, per update, its ``StepResult``, None, or the exception ``process`` would have
    raised (a ``MonitorError``, or anything preprocessing raised); a vehicle whose stage
    fails never stops the others."""
    if len({id(pipe) for pipe, _ in updates}) < len(updates):
        raise ValueError("process_batch takes one update per pipeline: a later one needs the earlier's result")
    out: list = [None] * len(updates)
    live = []
    for i, (pipe, sample) in enumerate(updates):
        try:
            if pipe._preprocess(sample):
                live.append((i, _Step(pipe, sample)))
        except Exception as e:  # noqa: BLE001 - the caller's to report, as from process()
            out[i] = e
    for stage in _STAGES:
        kept = []
        for i, st in live:
            try:
                stage(st)
                kept.append((i, st))
            except MonitorError as e:
                out[i] = e
            except Exception as e:  # one vehicle's numbers must never stop the service
                st.pipe._failed(e)
        live = kept
    for i, st in live:
        out[i] = StepResult(st.clean, st.state, st.prediction, st.path, st.radii, st.alerts)
    return out


@compiled
def _rounded_geodetic(centres, radii, normals, lat0, lon0, alt0, m, ncos):
    """A Prediction's numbers, rounded as ``np.round`` does (times 10**decimals, half to even,
    divided back): (4, H) latitude, longitude (8 decimals; ``LocalFrame.to_geodetic``),
    altitude and radius (2), and (H, 3) normals (4)."""
    geo = np.empty((4, len(centres)))
    out = np.empty((len(centres), 3))
    for i in range(len(centres)):
        lat = lat0 + math.degrees(centres[i, 1] / m)
        lon = (lon0 + math.degrees(centres[i, 0] / ncos) + 180.0) % 360.0 - 180.0
        geo[0, i] = np.rint(lat * 1e8) / 1e8
        geo[1, i] = np.rint(lon * 1e8) / 1e8
        geo[2, i] = np.rint((centres[i, 2] + alt0) * 1e2) / 1e2
        geo[3, i] = np.rint(radii[i] * 1e2) / 1e2
        for c in range(3):
            out[i, c] = np.rint(normals[i, c] * 1e4) / 1e4
    return geo, out


def warm_up(cfg: Config) -> float:
    """Run a throwaway pipeline of ``cfg`` over a synthetic 25 s orbit at 10 Hz (reported
    velocity, attitude and body rates), so that the compiled kernels (``monitor.jit``) are
    loaded from their cache, or after an install compiled, before a vehicle waits on them.
    Returns the seconds it took."""
    start = time.perf_counter()
    frame = LocalFrame(47.0, 8.0, 500.0)
    pipe = VehiclePipeline(0, cfg)
    t0, radius_m, speed_m_s = 1.7e9, 40.0, 12.0
    omega = speed_m_s / radius_m
    bank = math.atan(speed_m_s * omega / 9.80665)
    for i in range(250):
        t = 0.1 * i
        a = omega * t
        lat, lon, alt = frame.point_to_geodetic(radius_m * math.cos(a), radius_m * math.sin(a), 0.02 * i)
        course = a + math.pi / 2.0
        pipe.process(TelemetrySample(
            0, t0 + t, lat, lon, alt, speed_m_s * math.sin(course), speed_m_s * math.cos(course), -0.2,
            bank, 0.05, (math.pi / 2.0 - course) % (2.0 * math.pi), 955.0,
            0.0, omega * math.sin(bank), -omega * math.cos(bank), 0.0, 0.0, -9.81, t, t0 + t))
    return time.perf_counter() - start
