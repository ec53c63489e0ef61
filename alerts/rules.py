"""Per-update geofence checks and the alert lifecycle of one vehicle.

In, per accepted update: the time, the vehicle's ``LocalFrame``, its cleaned position
(ENU), the predicted centre path (``PredictedPath``: horizons (H,), centres (H, 3)) and
the calibrated envelope radii (H,), and the cleaned ``TelemetrySample``. Out: the
``Alert`` messages this update raises, updates, escalates, de-escalates or clears.

Levels (per fence, from ``alerts.fences.Scene.clearance``, the distance to the region the
vehicle must not enter, ≤ 0 meaning violating — on the edge counts as violating):

* **breach** — the current position violates the fence;
* **warning** — a predicted centre violates it within the horizon; ``time_to_breach_s``
  is interpolated linearly in clearance between the last compliant point (the current
  position at h = 0, or the previous horizon) and the first violating one;
* **advisory** — the envelope reaches the fence at some horizon while the centre path
  does not, at a horizon where the vehicle is predicted to be closer to the fence than
  it is now (closing); ``time_to_breach_s`` is then the (interpolated) time the envelope
  first reaches it. Without the closing condition a wide envelope would keep an
  advisory up behind a vehicle flying away from a fence (the sphere reaches back past
  the current position); such a vehicle must first turn, and the first prediction
  after the turn raises the advisory again, seconds ahead.

Envelope test: the **sphere** of radius ``r_k`` about the centre ``c_k``, not the paper's
circle of formulas (18)–(24) in the plane orthogonal to the direction of travel. The
sphere contains that circle (it is the conservative superset), it is what the envelope
radius is calibrated for (the true position falls inside the sphere with the configured
probability; the circle alone has measure zero and misses along-track error, which for a
vehicle flying straight at a fence is the error that matters), and its test is exact and
cheap: the sphere reaches the fence iff ``clearance(c_k) <= r_k``.

Lifecycle per (vehicle, fence), after DAIDALUS's alert levels with hysteresis and
persistence:

* **raise / escalate** — a breach at once (it must reach the operator within 1 s);
  warning and advisory when observed (that level or higher) in ``raise_m`` of the last
  ``raise_n`` updates. A level above the current one escalates the open episode.
* **hold / update** — a level holds while its condition is met with ``clear_margin_m``
  of slack (the breach: within the margin of the fence; the warning: a centre within the
  margin; the advisory: an envelope within the margin, at horizons whose centre is
  less than the margin farther from the fence than the vehicle is now). While the observed level equals
  the raised one, an update is sent at most every ``min_interval_s``.
* **de-escalate / clear** — once the raised level has not held for ``clear_after_s``, it
  drops to the highest lower level that still holds, or clears (``level="clear"``,
  ``cleared_t_s``). Raise and clear conditions differ by the margin and the persistence,
  so noise at a boundary does not make an alert flap.

Each episode has a stable id ``"{vehicle}-{fence}-{n}-{t_ms}"`` (episode number and the
millisecond it was raised: unique across service restarts, identical on a replay). Every
message carries the FENCE_STATUS fields: ``breach_count`` (breaches of this vehicle so
far, all fences) and ``breach_type`` (0 none, 1 min altitude, 2 max altitude, 3 boundary;
non-zero only on breach messages). ``distance_m`` is the current clearance: metres from
the fence while outside it, negative (the depth) while in breach.

Several inclusion fences mean inside all of them (each is checked on its own) unless
``GeofenceConfig.inclusion_union``: then they form one check named ``"inclusion union
(a, b, ...)"`` whose clearance is the largest of theirs (exact outside all of them; a
lower bound, so conservative, where they overlap or touch).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from monitor.config import AlertConfig, GeofenceConfig
from monitor.geo import LocalFrame
from monitor.messages import Alert, TelemetrySample
from monitor.protocols import PredictedPath

from .fences import BREACH_NONE, EDGE_TOLERANCE_M, Fence, Scene, project, scene_columns

NONE, ADVISORY, WARNING, BREACH = 0, 1, 2, 3
LEVEL_NAMES = ("none", "advisory", "warning", "breach")
NAN = float("nan")
#: Broad-phase slack: a fence is computed exactly once within this of any threshold.
_BROAD_SLACK_M = 1.0
#: UNIX-time seconds carry ~0.2 µs of rounding: 10 updates of 0.1 s make 1 s.
_TIME_SLACK_S = 1e-3


@dataclass(slots=True)
class Assessment:
    """What one update shows, per check column (all arrays (F,))."""

    observed: np.ndarray  # level met now (0..3)
    held: np.ndarray  # level met with the clear margin of slack (>= observed)
    time_to_breach_s: np.ndarray  # warning: centre crossing; advisory: envelope reaching; NaN
    clearance_m: np.ndarray  # of the current position (negative = depth of the breach)
    breach_type: np.ndarray


_LEVEL_ROWS = np.array([[ADVISORY], [WARNING], [BREACH]], dtype=np.int8)


def assess(scene: Scene, position_enu: np.ndarray, horizons_s: np.ndarray | None,
           centres_enu_m: np.ndarray | None, radii_m: np.ndarray | None, margin_m: float,
           union: tuple[np.ndarray, int] | None = None) -> Assessment:
    """The levels of one update against every column of ``scene`` (pure, vectorised).

    ``clearance_m`` is exact wherever a level is observed or held, a lower bound elsewhere
    (``Scene.bounded_clearance``). ``union`` = (inclusion columns, target column) folds
    several inclusion fences into one (``max`` of their clearances); the caller then
    ignores the other columns. A NaN centre shows nothing; a NaN radius counts as 0.
    """
    p0 = np.asarray(position_enu, dtype=float).reshape(3)
    have_path = horizons_s is not None and centres_enu_m is not None and len(horizons_s)
    if have_path:
        h = np.asarray(horizons_s, dtype=float)
        c = np.asarray(centres_enu_m, dtype=float).reshape(-1, 3)
        r = np.zeros(len(h)) if radii_m is None else np.asarray(radii_m, dtype=float)
        pts = np.empty((len(h) + 1, 3))
        pts[0] = p0
        pts[1:] = c
        thresholds = np.empty(len(h) + 1)
        thresholds[0] = 0.0
        thresholds[1:] = np.fmax(r, 0.0)  # fmax: a NaN radius counts as 0
        thresholds += max(margin_m, 0.0) + _BROAD_SLACK_M
        cl, any_near = scene.bounded_clearance(pts, thresholds)
        if not any_near:
            zeros = np.zeros(scene.size, dtype=np.int8)  # every fence beyond reach: nothing to say
            ttb = np.full(scene.size, NAN)
            return _fold(Assessment(zeros, zeros, ttb, cl[0], zeros), cl, union)
    else:
        cl, _ = scene.bounded_clearance(p0.reshape(1, 3), np.array([max(margin_m, 0.0) + _BROAD_SLACK_M]))
    if union is not None:
        cols, target = union
        cl[:, target] = cl[:, cols].max(axis=1)
    c0 = cl[0]
    tol = EDGE_TOLERANCE_M
    ttb = np.full(c0.shape, NAN)
    if have_path:
        margin = max(margin_m, tol)
        cp = cl[1:]
        g = cp - r[:, None]
        # The envelope counts only at horizons where the vehicle is predicted to be
        # closer to the fence than it is now (closing; with the margin to hold).
        g_raise = np.where(cp < c0, g, np.inf)
        g_hold = np.where(cp < c0 + margin, g, np.inf)
        # fmin ignores NaN: a NaN centre or radius never shows a level by itself.
        rows = np.empty((3, len(c0)))
        np.fmin.reduce(g_raise, axis=0, out=rows[0])
        np.fmin.reduce(cp, axis=0, out=rows[1])
        rows[2] = c0
        observed = ((rows <= tol) * _LEVEL_ROWS).max(axis=0)
        np.fmin.reduce(g_hold, axis=0, out=rows[0])
        held = ((rows <= margin) * _LEVEL_ROWS).max(axis=0)
        sel = np.flatnonzero((observed == WARNING) | (observed == ADVISORY))
        if len(sel):
            for j in sel:
                values = cp[:, j] if observed[j] == WARNING else g_raise[:, j]
                ttb[j] = _first_crossing(h, c0[j], values)
    else:
        observed = np.where(c0 <= tol, BREACH, NONE).astype(np.int8)  # no path: breach only
        held = np.where(c0 <= max(margin_m, tol), BREACH, NONE).astype(np.int8)
    btype = scene.breach_types(p0, c0) if observed.max(initial=0) == BREACH else np.zeros(c0.shape, np.int8)
    return Assessment(observed, held, ttb, c0, btype)


def _fold(a: Assessment, cl: np.ndarray, union: tuple[np.ndarray, int] | None) -> Assessment:
    if union is not None:
        a.clearance_m[union[1]] = cl[0, union[0]].max()
    return a


def _first_crossing(h: np.ndarray, c0: float, values: np.ndarray) -> float:
    """The time ``values`` (H,) first reaches 0 (≤ the edge tolerance), linear between
    horizons; the point before the first horizon is the current position (h = 0, ``c0``)."""
    hit = values <= EDGE_TOLERANCE_M
    k = int(np.argmax(hit))
    if not hit[k]:
        return NAN
    prev_v, prev_h = (float(values[k - 1]), float(h[k - 1])) if k else (float(c0), 0.0)
    v_k = float(values[k])
    if not math.isfinite(prev_v) or prev_v <= v_k:
        return float(h[k])
    frac = min(max(prev_v / (prev_v - v_k), 0.0), 1.0)
    return prev_h + (float(h[k]) - prev_h) * frac


@dataclass(slots=True)
class _Pair:
    """Lifecycle state of one (vehicle, check) pair."""

    level: int = NONE
    episodes: int = 0
    alert_id: str = ""
    last_emit_t_s: float = -math.inf
    #: Last time each level (index 1..3) held.
    last_held_t_s: list[float] = field(default_factory=lambda: [-math.inf] * 4)


class GeofenceMonitor:
    """Checks one vehicle against its fences on every update and runs the alert lifecycle.

    Pure (no I/O, no asyncio). ``update`` returns the alerts to deliver, in order.
    """

    def __init__(self, vehicle_id: int, fences: list[Fence], alert_cfg: AlertConfig | None = None,
                 geofence_cfg: GeofenceConfig | None = None):
        self.vehicle_id = int(vehicle_id)
        self.fences = list(fences)
        self.alert_cfg = alert_cfg or AlertConfig()
        self.geofence_cfg = geofence_cfg or GeofenceConfig()
        #: FENCE_STATUS.breach_count: breaches of this vehicle so far, over all fences.
        self.breach_count = 0
        #: FENCE_STATUS.breach_type of the latest breach (0 before any).
        self.last_breach_type = BREACH_NONE
        self._frame: LocalFrame | None = None
        self._scene: Scene | None = None
        self._m = int(self.alert_cfg.raise_m)
        self._n = int(self.alert_cfg.raise_n)
        self._hist_i = 0
        self._layout()

    # -- scene -----------------------------------------------------------------------

    def _layout(self) -> None:
        """Column layout of the checks (``alerts.fences.scene_columns``): polygon fences,
        circle fences, the global altitude limits; the inclusion fences folded into one
        check when ``inclusion_union``; names made unique."""
        g = self.geofence_cfg
        layout = scene_columns(self.fences, g.min_alt_m, g.max_alt_m)
        names = [name for _, name, _ in layout]
        kinds = [kind for _, _, kind in layout]
        cols = list(range(len(layout)))
        union = None
        incl = [j for j, k in enumerate(kinds) if k == "inclusion"]
        if g.inclusion_union and len(incl) > 1:
            union = (np.array(incl, dtype=np.intp), incl[0])
            names[incl[0]] = "inclusion union (" + ", ".join(names[j] for j in incl) + ")"
            cols = [j for j in cols if j not in incl[1:]]
        # Unique names keep ids and messages unambiguous when files repeat a name.
        seen: dict[str, int] = {}
        self._names = []
        for j in cols:
            seen[names[j]] = seen.get(names[j], 0) + 1
            self._names.append(names[j] if seen[names[j]] == 1 else f"{names[j]}#{seen[names[j]]}")
        self._kinds = [kinds[j] for j in cols]
        self._cols = np.array(cols, dtype=np.intp)
        self._all_cols = len(cols) == len(layout)
        self._union = union
        self._pairs = [_Pair() for _ in cols]
        self._active = np.zeros(len(cols), dtype=bool)
        self._hist = np.zeros((self._n, len(cols)), dtype=np.int8)

    def _prepare(self, frame: LocalFrame) -> None:
        """Project the fences on ``frame`` once (again only if the frame changes)."""
        g = self.geofence_cfg
        self._scene = project(self.fences, frame, g.min_alt_m, g.max_alt_m)
        self._frame = frame

    @property
    def check_names(self) -> list[str]:
        """The names of the checks (fences, union, altitude limits) in column order."""
        return list(self._names)

    def assess(self, frame: LocalFrame, position_enu: np.ndarray, path: PredictedPath | None,
               radii_m: np.ndarray | None) -> Assessment:
        """The levels of one update without touching the lifecycle."""
        if self._scene is None or (frame is not self._frame and frame != self._frame):
            self._prepare(frame)
        horizons = centres = None
        if path is not None:
            horizons, centres = path.horizons_s, path.centres_enu_m
        a = assess(self._scene, position_enu, horizons, centres, radii_m, self.alert_cfg.clear_margin_m,
                   self._union)
        if not self._all_cols:
            c = self._cols
            a = Assessment(a.observed[c], a.held[c], a.time_to_breach_s[c], a.clearance_m[c], a.breach_type[c])
        return a

    # -- lifecycle -------------------------------------------------------------------

    def update(self, t_s: float, frame: LocalFrame, position_enu: np.ndarray,
               path: PredictedPath | None, radii_m: np.ndarray | None,
               sample: TelemetrySample | None = None) -> list[Alert]:
        """Alerts raised, updated, escalated, de-escalated or cleared by this update."""
        if not self.fences and not (math.isfinite(self.geofence_cfg.min_alt_m)
                                    or math.isfinite(self.geofence_cfg.max_alt_m)):
            return []
        a = self.assess(frame, position_enu, path, radii_m)
        self._position = np.asarray(position_enu, dtype=float).reshape(1, 3)
        self._hist[self._hist_i % self._n] = a.observed
        self._hist_i += 1
        candidates = np.flatnonzero((a.held > 0) | self._active)
        if not len(candidates):
            return []
        if sample is not None:
            lat, lon, alt = sample.lat_deg, sample.lon_deg, sample.alt_m
        else:
            la, lo, al = frame.to_geodetic(*np.asarray(position_enu, dtype=float)[:3])
            lat, lon, alt = float(la), float(lo), float(al)
        out: list[Alert] = []
        cfg = self.alert_cfg
        hist = (self._hist if self._hist_i >= self._n else self._hist[:self._hist_i])[:, candidates]
        # M of the last N observations at that level or above.
        warn_ok = ((hist >= WARNING).sum(axis=0) >= self._m).tolist()
        adv_ok = ((hist >= ADVISORY).sum(axis=0) >= self._m).tolist()
        observed, held_levels = a.observed[candidates].tolist(), a.held[candidates].tolist()
        for i, j in enumerate(candidates.tolist()):
            pair = self._pairs[j]
            obs, held = observed[i], held_levels[i]
            for level in range(1, held + 1):
                pair.last_held_t_s[level] = t_s
            if obs == BREACH:
                target = BREACH
            else:
                target = WARNING if warn_ok[i] else (ADVISORY if adv_ok[i] else NONE)
                target = min(target, held)  # never raise what no longer holds
            kind = None
            if target > pair.level:
                if pair.level == NONE:
                    pair.episodes += 1
                    pair.alert_id = f"{self.vehicle_id}-{self._names[j]}-{pair.episodes}-{int(round(t_s * 1000))}"
                if target == BREACH:
                    self.breach_count += 1
                    self.last_breach_type = int(a.breach_type[j]) or 3
                pair.level = target
                kind = "raise"
            elif pair.level > NONE:
                clear_after = cfg.clear_after_s - _TIME_SLACK_S
                if t_s - pair.last_held_t_s[pair.level] >= clear_after:
                    lower = NONE
                    for level in range(pair.level - 1, 0, -1):
                        if t_s - pair.last_held_t_s[level] < clear_after:
                            lower = level
                            break
                    pair.level = lower
                    kind = "lower" if lower else "clear"
                elif obs >= pair.level and t_s - pair.last_emit_t_s >= cfg.min_interval_s - _TIME_SLACK_S:
                    kind = "update"
            if kind is None:
                continue
            pair.last_emit_t_s = t_s
            self._active[j] = pair.level > NONE
            out.append(self._alert(j, kind, t_s, a, lat, lon, alt))
        return out

    def _alert(self, j: int, kind: str, t_s: float, a: Assessment, lat: float, lon: float,
               alt: float) -> Alert:
        pair = self._pairs[j]
        level = pair.level
        clearance = float(a.clearance_m[j])
        if not a.held[j]:
            clearance = self._exact_clearance(j)  # far from it: ``a`` holds a lower bound
        ttb = float(a.time_to_breach_s[j]) if level in (ADVISORY, WARNING) else (0.0 if level == BREACH else NAN)
        if level in (ADVISORY, WARNING) and int(a.observed[j]) != level:
            ttb = NAN  # held by hysteresis only: no fresh crossing time for this level
        btype = int(a.breach_type[j]) if level == BREACH else BREACH_NONE
        if level == BREACH and not btype:
            btype = self.last_breach_type
        return Alert(
            id=pair.alert_id, vehicle_id=self.vehicle_id, t_s=float(t_s),
            level=LEVEL_NAMES[level] if level else "clear", fence=self._names[j],
            time_to_breach_s=ttb, distance_m=clearance, lat_deg=float(lat), lon_deg=float(lon),
            alt_m=float(alt), message=self._message(j, level, kind, ttb, clearance, btype),
            breach_count=self.breach_count, breach_type=btype,
            cleared_t_s=float(t_s) if level == NONE else NAN,
        )

    def _exact_clearance(self, j: int) -> float:
        c = self._scene.clearance(self._position)[0]
        if self._union is not None and self._cols[j] == self._union[1]:
            return float(c[self._union[0]].max())
        return float(c[self._cols[j]])

    def _message(self, j: int, level: int, kind: str, ttb: float, clearance: float, btype: int) -> str:
        who = f"vehicle {self.vehicle_id}"
        kind_name = self._kinds[j]
        name = self._names[j]
        what = f"{kind_name} {name!r}" if kind_name != "altitude" else f"the {name} limit"
        when = f" in {ttb:.1f} s" if math.isfinite(ttb) else ""
        if level == BREACH:
            how = {1: "below the floor of", 2: "above the ceiling of"}.get(btype, "breached") \
                if kind_name == "inclusion" else "breached"
            if kind_name == "inclusion" and btype == 3:
                how = "outside"
            depth = f" ({-clearance:.0f} m)" if math.isfinite(clearance) and clearance < 0 else ""
            return f"{who} {how} {what}{depth}"
        if level == WARNING:
            return f"{who} predicted to breach {what}{when} ({max(clearance, 0.0):.0f} m)"
        if level == ADVISORY:
            return f"{who} envelope reaches {what}{when} ({max(clearance, 0.0):.0f} m)"
        return f"{who} clear of {what} ({clearance:.0f} m)"

    def open_alerts(self) -> dict[str, str]:
        """Check name → raised level of every open episode."""
        return {self._names[j]: LEVEL_NAMES[p.level] for j, p in enumerate(self._pairs) if p.level}


__all__ = ["GeofenceMonitor", "Assessment", "assess", "LEVEL_NAMES", "NONE", "ADVISORY", "WARNING", "BREACH"]
