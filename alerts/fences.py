"""Geofences: file parsing and validation, and the geometry of the per-update checks.

In: a GeoJSON FeatureCollection or the ``geoFence`` section of a QGroundControl ``.plan``
file (the format is chosen by content, not by file name). Out: ``Fence`` records (frozen,
geodetic), and, once per vehicle, a ``Scene``: the fences projected on that vehicle's
``LocalFrame`` as flat numpy arrays, whose ``clearance(points)`` is the signed distance of
each point to the *violating* set of each fence (positive = compliant).

File formats
------------
GeoJSON: ``Polygon`` and ``MultiPolygon`` features (rings of ``[lon, lat]``, holes
allowed; a closing vertex equal to the first is optional) and ``Point`` features with a
``radius_m`` property (circles). Properties: ``name`` (default ``"<type> <index>"``),
``type`` = ``inclusion`` | ``exclusion`` (synonyms ``keep_in`` / ``keep_out``, also with
a hyphen), optional ``floor_m`` / ``ceiling_m`` with an explicit ``frame`` = ``amsl`` |
``home`` (required as soon as one altitude is given). QGroundControl: ``geoFence``
version 2, ``polygons`` (``inclusion`` bool, ``polygon`` of ``[lat, lon]``) and ``circles``
(``inclusion`` bool, ``circle`` = ``{center: [lat, lon], radius}``); these have no name
in QGC, so they are named ``"polygon <i>"`` / ``"circle <i>"`` unless the item carries a
``name`` key.

Every problem is one ``FenceError`` line naming the file, the feature (index and name) and
what is wrong: fewer than three distinct vertices, a self-intersecting ring (or an
invalid polygon: a hole outside its shell, overlapping parts), latitude or longitude out
of range, floor at or above ceiling, unknown type, a circle without a positive radius,
duplicate names.

Geometry
--------
The checks run on the vehicle's local tangent plane (``monitor.geo.LocalFrame``, which
wraps longitude differences, so polygons across the antimeridian are continuous there).
A fence is a horizontal region A (polygon with holes / several parts, or a disc) extruded
between ``floor`` and ``ceiling`` (±∞ when absent). Its signed distance is the exact
extrusion formula ``sd = |(max(qh,0), max(qv,0))| + min(max(qh,qv), 0)`` with ``qh`` the
signed horizontal distance to A (crossing-number parity over all edges of all rings, so
either winding order works, and the distance to the nearest edge) and ``qv`` the signed
distance to the altitude band. The clearance is ``sd`` for an exclusion fence and ``-sd``
for an inclusion fence: in both cases the distance to the region the vehicle must not
enter, positive while compliant.

**On the edge is a breach** for both kinds: a position is violating when its clearance is
``<= EDGE_TOLERANCE_M``. The fence line is the limit the operator drew; the conservative
reading for a keep-in (the inclusion polygon is open) and for a keep-out (the exclusion
polygon is closed) is the same: touching it is reaching it.

Global altitude limits (``GeofenceConfig.min_alt_m`` / ``max_alt_m``, AMSL) are two more
columns of the scene, named ``"min altitude"`` and ``"max altitude"``.

Cost: an update tests the current position and the H predicted centres against every
fence. ``Scene.bounded_clearance`` first bounds each fence's clearance from its last
exact value (a 1-Lipschitz function: cheap (H+1, F) arithmetic, no edges) and runs the
exact edge computation only for the fences — and the points — that could come within a
threshold; a vehicle in open air pays for the bound alone. The bound never changes a
verdict (``tests/test_fence_properties.py`` checks it); ``uavmon bench geofence`` prints
the figures.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from shapely.geometry import LinearRing, MultiPoint, MultiPolygon, Point, Polygon
from shapely.validation import explain_validity

from monitor.errors import FenceError
from monitor.geo import LocalFrame

NAN = float("nan")

#: A point closer than this to a fence's boundary counts as on it (and on it is a breach).
EDGE_TOLERANCE_M = 1e-6

KINDS = ("inclusion", "exclusion")
_KIND_SYNONYMS = {
    "inclusion": "inclusion", "keep_in": "inclusion", "keep-in": "inclusion",
    "exclusion": "exclusion", "keep_out": "exclusion", "keep-out": "exclusion",
}
FRAMES = ("amsl", "home")

#: FENCE_STATUS.breach_type values (MAVLink FENCE_BREACH).
BREACH_NONE, BREACH_MINALT, BREACH_MAXALT, BREACH_BOUNDARY = 0, 1, 2, 3

LatLon = tuple[float, float]
Ring = tuple[LatLon, ...]


@dataclass(frozen=True, slots=True)
class Fence:
    """One geofence, geodetic. ``kind`` inclusion (keep-in) | exclusion (keep-out).

    A polygon fence has ``polygons_deg``: parts → rings (exterior first, then holes) →
    ``(lat_deg, lon_deg)`` vertices, not closed. A circle fence has ``centre_deg``
    ``(lat_deg, lon_deg)`` and ``radius_m``. ``floor_m`` / ``ceiling_m`` are NaN when
    absent, AMSL metres (``frame="amsl"``) or metres above home (``frame="home"``: the
    AMSL altitude of the vehicle's first fix). ``source`` says where it was read.
    """

    name: str
    kind: str
    shape: str
    polygons_deg: tuple[tuple[Ring, ...], ...] = ()
    centre_deg: LatLon = (NAN, NAN)
    radius_m: float = NAN
    floor_m: float = NAN
    ceiling_m: float = NAN
    frame: str = "amsl"
    source: str = ""

    def __post_init__(self):
        where = self.source or f"fence {self.name!r}"
        if self.kind not in KINDS:
            raise FenceError(f"{where}: kind must be inclusion or exclusion, got {self.kind!r}")
        if self.frame not in FRAMES:
            raise FenceError(f"{where}: frame must be amsl or home, got {self.frame!r}")
        if self.shape == "circle":
            if not (math.isfinite(self.radius_m) and self.radius_m > 0):
                raise FenceError(f"{where}: circle without a positive radius")
        elif self.shape == "polygon":
            if not self.polygons_deg or any(len(r) < 3 for p in self.polygons_deg for r in p):
                raise FenceError(f"{where}: polygon with fewer than three vertices")
        else:
            raise FenceError(f"{where}: shape must be polygon or circle, got {self.shape!r}")
        if self.floor_m >= self.ceiling_m:
            raise FenceError(f"{where}: floor_m {self.floor_m:g} is not below ceiling_m {self.ceiling_m:g}")

    @property
    def vertices_deg(self) -> Ring:
        """The exterior ring of the first part (``()`` for a circle)."""
        return self.polygons_deg[0][0] if self.polygons_deg else ()

    def floor_up_m(self, frame: LocalFrame) -> float:
        """The floor as the ``up`` coordinate of ``frame`` (−∞ when absent)."""
        return _to_up(self.floor_m, self.frame, frame, -math.inf)

    def ceiling_up_m(self, frame: LocalFrame) -> float:
        """The ceiling as the ``up`` coordinate of ``frame`` (+∞ when absent)."""
        return _to_up(self.ceiling_m, self.frame, frame, math.inf)

    def to_shapely(self, frame: LocalFrame, circle_segments: int = 64):
        """The horizontal region on ``frame`` (east, north metres) as a shapely geometry."""
        if self.shape == "circle":
            e, n, _ = frame.to_enu(self.centre_deg[0], self.centre_deg[1], 0.0)
            return Point(float(e), float(n)).buffer(self.radius_m, quad_segs=circle_segments // 4)
        parts = []
        for rings in self.polygons_deg:
            xy = [_ring_enu(r, frame) for r in rings]
            parts.append(Polygon(xy[0], xy[1:]))
        return parts[0] if len(parts) == 1 else MultiPolygon(parts)


def circle_fence(name: str, kind: str, lat_deg: float, lon_deg: float, radius_m: float,
                 floor_m: float = NAN, ceiling_m: float = NAN, frame: str = "amsl") -> Fence:
    """A circular fence built in code (evaluation, tests)."""
    return Fence(name=name, kind=kind, shape="circle", centre_deg=(float(lat_deg), float(lon_deg)),
                 radius_m=float(radius_m), floor_m=floor_m, ceiling_m=ceiling_m, frame=frame,
                 source=f"fence {name!r}")


def polygon_fence(name: str, kind: str, vertices_deg, floor_m: float = NAN,
                  ceiling_m: float = NAN, frame: str = "amsl") -> Fence:
    """A one-ring polygon fence built in code from ``(lat_deg, lon_deg)`` vertices."""
    ring = tuple((float(a), float(b)) for a, b in vertices_deg)
    return Fence(name=name, kind=kind, shape="polygon", polygons_deg=((ring,),),
                 floor_m=floor_m, ceiling_m=ceiling_m, frame=frame, source=f"fence {name!r}")


def _to_up(value_m: float, fence_frame: str, frame: LocalFrame, absent: float) -> float:
    if not math.isfinite(value_m):
        return absent
    return value_m if fence_frame == "home" else value_m - frame.alt0_m


def _ring_enu(ring: Ring, frame: LocalFrame) -> np.ndarray:
    lat = np.array([v[0] for v in ring])
    lon = np.array([v[1] for v in ring])
    e, n, _ = frame.to_enu(lat, lon, 0.0)
    return np.stack([e, n], axis=1)


# --------------------------------------------------------------------------- parsing


def load_fences(path: str) -> list[Fence]:
    """The fences of a GeoJSON FeatureCollection or a QGroundControl ``.plan`` file.

    Raises ``FenceError`` (one line: file, feature, problem) for anything that does not
    validate; an empty collection is valid and gives ``[]``.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise FenceError(f"{path}: cannot read: {e}") from e
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise FenceError(f"{path}: not JSON: {e.msg} at line {e.lineno} column {e.colno}") from e
    return parse_fences(data, str(path))


def parse_fences(data: Any, where: str = "<fences>") -> list[Fence]:
    """The fences of an already decoded GeoJSON or ``.plan`` document (see ``load_fences``)."""
    if isinstance(data, dict) and data.get("type") in ("FeatureCollection", "Feature"):
        fences = _parse_geojson(data, where)
    elif isinstance(data, dict) and ("geoFence" in data or data.get("fileType") == "Plan"):
        fences = _parse_plan(data, where)
    else:
        raise FenceError(f"{where}: neither a GeoJSON FeatureCollection nor a QGroundControl .plan")
    seen: dict[str, str] = {}
    for f in fences:
        if f.name in seen:
            raise FenceError(f"{f.source}: duplicate name {f.name!r} (also {seen[f.name].split(': ', 1)[1]})")
        seen[f.name] = f.source
    return fences


def _parse_geojson(data: dict, where: str) -> list[Fence]:
    if data["type"] == "Feature":
        features = [data]
    else:
        features = data.get("features")
        if not isinstance(features, list):
            raise FenceError(f"{where}: FeatureCollection without a 'features' list")
    return [_parse_feature(feat, i, where) for i, feat in enumerate(features)]


def _parse_feature(feat: Any, index: int, where: str) -> Fence:
    at = f"{where}: feature {index}"
    if not isinstance(feat, dict):
        raise FenceError(f"{at}: not a GeoJSON Feature object")
    props = feat.get("properties") or {}
    if not isinstance(props, dict):
        raise FenceError(f"{at}: properties is not an object")
    name = props.get("name")
    if name is not None:
        if not isinstance(name, str) or not name.strip():
            raise FenceError(f"{at}: name must be a non-empty string, got {name!r}")
        name = name.strip()
        at = f"{at} ({name!r})"
    raw_kind = props.get("type")
    if raw_kind is None:
        raise FenceError(f"{at}: missing type (expected inclusion, exclusion, keep_in or keep_out)")
    kind = _KIND_SYNONYMS.get(str(raw_kind).strip().lower()) if isinstance(raw_kind, str) else None
    if kind is None:
        raise FenceError(f"{at}: unknown type {raw_kind!r} (expected inclusion, exclusion, keep_in or keep_out)")
    if name is None:
        name = f"{kind} {index}"
    floor_m, ceiling_m, frame = _altitudes(props, at)
    geom = feat.get("geometry")
    if not isinstance(geom, dict) or "type" not in geom:
        raise FenceError(f"{at}: no geometry")
    gtype = geom["type"]
    coords = geom.get("coordinates")
    common = dict(name=name, kind=kind, floor_m=floor_m, ceiling_m=ceiling_m, frame=frame, source=at)
    if gtype == "Point":
        lat, lon = _lonlat(coords, at, "the point")
        radius = props.get("radius_m", props.get("radius"))
        if not _is_number(radius) or not math.isfinite(radius) or radius <= 0:
            raise FenceError(f"{at}: circle (Point) without a positive radius_m (got {radius!r})")
        return Fence(shape="circle", centre_deg=(lat, lon), radius_m=float(radius), **common)
    if gtype == "Polygon":
        polys = [coords]
    elif gtype == "MultiPolygon":
        if not isinstance(coords, list) or not coords:
            raise FenceError(f"{at}: MultiPolygon without polygons")
        polys = coords
    else:
        raise FenceError(f"{at}: unsupported geometry {gtype!r} (expected Polygon, MultiPolygon or Point)")
    parts = []
    for k, poly in enumerate(polys):
        label = "polygon" if gtype == "Polygon" else f"part {k}"
        if not isinstance(poly, list) or not poly:
            raise FenceError(f"{at}: {label} has no rings")
        rings = tuple(_ring([_lonlat(v, at, f"{label} ring {j} vertex {m}") for m, v in _items(ring, at, label)],
                            at, f"{label} ring {j}")
                      for j, ring in enumerate(poly))
        parts.append(rings)
    parts_t = tuple(parts)
    _check_polygons(parts_t, at)
    return Fence(shape="polygon", polygons_deg=parts_t, **common)


def _items(ring: Any, at: str, label: str):
    if not isinstance(ring, list):
        raise FenceError(f"{at}: {label}: a ring is not a list of vertices")
    return enumerate(ring)


def _lonlat(v: Any, at: str, what: str) -> LatLon:
    """(lat, lon) of a GeoJSON position ``[lon, lat, (alt)]``."""
    if not isinstance(v, (list, tuple)) or len(v) < 2 or not all(_is_number(x) for x in v[:2]):
        raise FenceError(f"{at}: {what} is not a [lon, lat] position: {v!r}")
    return _checked_latlon(float(v[1]), float(v[0]), at, what)


def _latlon(v: Any, at: str, what: str) -> LatLon:
    """(lat, lon) of a QGroundControl vertex ``[lat, lon]``."""
    if not isinstance(v, (list, tuple)) or len(v) < 2 or not all(_is_number(x) for x in v[:2]):
        raise FenceError(f"{at}: {what} is not a [lat, lon] pair: {v!r}")
    return _checked_latlon(float(v[0]), float(v[1]), at, what)


def _checked_latlon(lat: float, lon: float, at: str, what: str) -> LatLon:
    if not (math.isfinite(lat) and -90.0 <= lat <= 90.0):
        raise FenceError(f"{at}: {what}: latitude {lat:g} out of range [-90, 90]")
    if not (math.isfinite(lon) and -180.0 <= lon <= 180.0):
        raise FenceError(f"{at}: {what}: longitude {lon:g} out of range [-180, 180]")
    return lat, lon


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool)


def _ring(vertices: list[LatLon], at: str, label: str) -> Ring:
    """Drop the closing vertex and repeated vertices; at least three must remain."""
    out: list[LatLon] = []
    for v in vertices:
        if not out or v != out[-1]:
            out.append(v)
    if len(out) > 1 and out[0] == out[-1]:
        out.pop()
    if len(out) < 3:
        raise FenceError(f"{at}: {label} has {len(out)} distinct vertices (at least 3 needed)")
    return tuple(out)


def _check_polygons(parts: tuple[tuple[Ring, ...], ...], at: str) -> None:
    """Rings simple and with area, holes inside shells, parts disjoint: on a local plane."""
    lat0, lon0 = parts[0][0][0]
    frame = LocalFrame(lat0, lon0, 0.0)
    shapes = []
    for k, rings in enumerate(parts):
        label = "polygon" if len(parts) == 1 else f"part {k}"
        xy = []
        for j, ring in enumerate(rings):
            pts = _ring_enu(ring, frame)
            lr = LinearRing(pts)
            if MultiPoint(pts).convex_hull.area <= 1e-6:
                raise FenceError(f"{at}: {label} ring {j} has no area (collinear vertices)")
            if not lr.is_simple:
                raise FenceError(f"{at}: {label} ring {j} intersects itself")
            xy.append(pts)
        poly = Polygon(xy[0], xy[1:])
        if not poly.is_valid:
            raise FenceError(f"{at}: {label} is not a valid polygon: {explain_validity(poly)}")
        shapes.append(poly)
    if len(shapes) > 1:
        mp = MultiPolygon(shapes)
        if not mp.is_valid:
            raise FenceError(f"{at}: parts overlap or touch: {explain_validity(mp)}")


def _altitudes(props: dict, at: str) -> tuple[float, float, str]:
    values = []
    for key in ("floor_m", "ceiling_m"):
        v = props.get(key)
        if v is None:
            values.append(NAN)
        elif not _is_number(v) or not math.isfinite(v):
            raise FenceError(f"{at}: {key} must be a number of metres, got {v!r}")
        else:
            values.append(float(v))
    floor_m, ceiling_m = values
    raw_frame = props.get("frame")
    if raw_frame is None:
        if math.isfinite(floor_m) or math.isfinite(ceiling_m):
            raise FenceError(f"{at}: floor_m/ceiling_m given without frame (amsl or home)")
        frame = "amsl"
    else:
        frame = str(raw_frame).strip().lower() if isinstance(raw_frame, str) else ""
        if frame not in FRAMES:
            raise FenceError(f"{at}: unknown frame {raw_frame!r} (expected amsl or home)")
    if floor_m >= ceiling_m:
        raise FenceError(f"{at}: floor_m {floor_m:g} is not below ceiling_m {ceiling_m:g}")
    return floor_m, ceiling_m, frame


def _parse_plan(data: dict, where: str) -> list[Fence]:
    gf = data.get("geoFence")
    if gf is None:
        return []
    if not isinstance(gf, dict):
        raise FenceError(f"{where}: geoFence is not an object")
    version = gf.get("version", 2)
    if version != 2:
        raise FenceError(f"{where}: geoFence version {version!r} is not supported (expected 2)")
    fences: list[Fence] = []
    for key in ("polygons", "circles"):
        items = gf.get(key, [])
        if not isinstance(items, list):
            raise FenceError(f"{where}: geoFence.{key} is not a list")
        for i, item in enumerate(items):
            fences.append(_parse_plan_item(item, key[:-1], i, where))
    return fences


def _parse_plan_item(item: Any, what: str, index: int, where: str) -> Fence:
    at = f"{where}: geoFence {what} {index}"
    if not isinstance(item, dict):
        raise FenceError(f"{at}: not an object")
    name = item.get("name", f"{what} {index}")
    if not isinstance(name, str) or not name.strip():
        raise FenceError(f"{at}: name must be a non-empty string, got {name!r}")
    name = name.strip()
    at = f"{at} ({name!r})"
    inclusion = item.get("inclusion")
    if not isinstance(inclusion, bool):
        raise FenceError(f"{at}: inclusion must be true or false, got {inclusion!r}")
    kind = "inclusion" if inclusion else "exclusion"
    if what == "circle":
        circle = item.get("circle")
        if not isinstance(circle, dict):
            raise FenceError(f"{at}: no circle object")
        lat, lon = _latlon(circle.get("center"), at, "center")
        radius = circle.get("radius")
        if not _is_number(radius) or not math.isfinite(radius) or radius <= 0:
            raise FenceError(f"{at}: circle without a positive radius (got {radius!r})")
        return Fence(name=name, kind=kind, shape="circle", centre_deg=(lat, lon),
                     radius_m=float(radius), source=at)
    vertices = item.get("polygon")
    if not isinstance(vertices, list):
        raise FenceError(f"{at}: no polygon vertex list")
    ring = _ring([_latlon(v, at, f"vertex {m}") for m, v in enumerate(vertices)], at, "polygon")
    parts = ((ring,),)
    _check_polygons(parts, at)
    return Fence(name=name, kind=kind, shape="polygon", polygons_deg=parts, source=at)


# --------------------------------------------------------------------------- describe


def describe(fences: list[Fence], frame: LocalFrame | None = None) -> str:
    """What was understood, one line per fence (for ``uavmon fence check``)."""
    if not fences:
        return "no fences"
    lines = [f"{len(fences)} fence{'s' if len(fences) != 1 else ''}:"]
    for f in fences:
        if f.shape == "circle":
            lat, lon = f.centre_deg
            geo = f"circle centre {lat:.7f}, {lon:.7f} radius {f.radius_m:g} m"
            own = frame or LocalFrame(lat, lon, 0.0)
        else:
            lat, lon = f.vertices_deg[0]
            own = frame or LocalFrame(lat, lon, 0.0)
            nv = sum(len(r) for p in f.polygons_deg for r in p)
            holes = sum(len(p) - 1 for p in f.polygons_deg)
            parts = len(f.polygons_deg)
            geo = (f"polygon {nv} vertices" + (f", {parts} parts" if parts > 1 else "")
                   + (f", {holes} hole{'s' if holes > 1 else ''}" if holes else ""))
        region = f.to_shapely(own)
        geo += f", area {region.area / 1e6:.4g} km², perimeter {region.length:.0f} m"
        alt = []
        if math.isfinite(f.floor_m):
            alt.append(f"floor {f.floor_m:g} m")
        if math.isfinite(f.ceiling_m):
            alt.append(f"ceiling {f.ceiling_m:g} m")
        alts = (", ".join(alt) + (" AMSL" if f.frame == "amsl" else " above home")) if alt else "all altitudes"
        lines.append(f"  {f.kind} {f.name!r}: {geo}; {alts}")
    return "\n".join(lines)


# --------------------------------------------------------------------------- geometry


def scene_columns(fences: list[Fence], min_alt_m: float = NAN,
                  max_alt_m: float = NAN) -> list[tuple[int, str, str]]:
    """The column layout of a ``Scene``: ``(index in fences or -1, name, kind)`` for the
    polygon fences, then the circle fences (each in the order given), then the global
    altitude limits ``"min altitude"`` / ``"max altitude"`` (kind ``"altitude"``) when set."""
    cols = [(i, f.name, f.kind) for i, f in enumerate(fences) if f.shape == "polygon"]
    cols += [(i, f.name, f.kind) for i, f in enumerate(fences) if f.shape == "circle"]
    if math.isfinite(min_alt_m):
        cols.append((-1, "min altitude", "altitude"))
    if math.isfinite(max_alt_m):
        cols.append((-1, "max altitude", "altitude"))
    return cols


class _Edges:
    """The edges of some polygon fences, grouped by fence, as flat arrays for reduceat."""

    __slots__ = ("cols", "ax", "ay", "by", "dx", "dy", "inv_len2", "slope_x", "offsets")

    def __init__(self, cols: np.ndarray, segs: list[np.ndarray]):
        self.cols = np.asarray(cols, dtype=np.intp)
        allseg = np.vstack(segs)
        self.ax, self.ay = allseg[:, 0].copy(), allseg[:, 1].copy()
        self.by = allseg[:, 3].copy()
        self.dx, self.dy = allseg[:, 2] - allseg[:, 0], allseg[:, 3] - allseg[:, 1]
        len2 = self.dx ** 2 + self.dy ** 2
        self.inv_len2 = np.where(len2 > 0, 1.0 / np.where(len2 > 0, len2, 1.0), 0.0)
        self.slope_x = np.where(self.dy != 0, self.dx / np.where(self.dy != 0, self.dy, 1.0), 0.0)
        self.offsets = np.cumsum([0] + [len(e) for e in segs[:-1]]).astype(np.intp)

    def signed_distance(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """(K, len(cols)) signed distance of points to each polygon (positive outside).

        The sign is the crossing-number parity over every ring (even-odd: holes, parts
        and either winding order work), the magnitude the distance to the nearest edge.
        """
        px, py = e[:, None], n[:, None]
        wx = px - self.ax
        wy = py - self.ay
        t = wx * self.dx
        t += wy * self.dy
        t *= self.inv_len2
        np.maximum(t, 0.0, out=t)
        np.minimum(t, 1.0, out=t)
        ex = t * self.dx
        np.subtract(wx, ex, out=ex)
        t *= self.dy
        np.subtract(wy, t, out=t)
        ex *= ex
        t *= t
        ex += t
        d = np.sqrt(np.minimum.reduceat(ex, self.offsets, axis=1))
        # Crossing number with the half-open rule on y (an edge counts when it straddles
        # the ray to +east), so a ray through a vertex is counted once; the straddle is
        # decided on the stored coordinates, not on differences that could round.
        straddle = (self.ay > py) ^ (self.by > py)
        wy *= self.slope_x
        crosses = wx < wy
        crosses &= straddle
        odd = np.logical_xor.reduceat(crosses, self.offsets, axis=1)
        np.negative(d, out=d, where=odd)
        return d


class _Columns:
    """Exact clearance of some columns of a scene (its narrow phase).

    ``cols`` are scene column indices, grouped polygon, circle, altitude as in the scene.
    """

    def __init__(self, scene: "Scene", cols: np.ndarray):
        self.cols = np.asarray(cols, dtype=np.intp)
        polys = self.cols[self.cols < scene.n_poly]
        circles = self.cols[(self.cols >= scene.n_poly) & (self.cols < scene.n_fences)] - scene.n_poly
        self.n_poly, self.n_circle = len(polys), len(circles)
        self.n_shaped = self.n_poly + self.n_circle
        self.edges = _Edges(np.arange(len(polys)), [scene._poly_segs[i] for i in polys]) if len(polys) else None
        self.circle_e, self.circle_n = scene._circle_e[circles], scene._circle_n[circles]
        self.circle_r = scene._circle_r[circles]
        self.floor_u, self.ceil_u = scene.floor_u[self.cols], scene.ceil_u[self.cols]
        self.sign = scene.sign[self.cols]
        banded = np.flatnonzero(np.isfinite(self.floor_u) | np.isfinite(self.ceil_u))
        self.banded = slice(None) if len(banded) == len(self.cols) else (banded if len(banded) else None)

    def horizontal(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """(K, len(cols)) signed horizontal distances (−∞ for the altitude limits)."""
        out = np.full((e.shape[0], len(self.cols)), -np.inf)
        if self.edges is not None:
            out[:, :self.n_poly] = self.edges.signed_distance(e, n)
        if self.n_circle:
            d = np.hypot(e[:, None] - self.circle_e, n[:, None] - self.circle_n)
            d -= self.circle_r
            out[:, self.n_poly:self.n_shaped] = d
        return out

    def clearance(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(K, len(cols)) exact clearance of the points ``p`` (K, 3), and the horizontal
        signed distances of the first point (len(cols),)."""
        qh = self.horizontal(p[:, 0], p[:, 1])
        qh0 = qh[0].copy()
        b = self.banded
        if b is not None:
            u = p[:, 2:3]
            q = qh[:, b]
            qv = np.maximum(self.floor_u[b] - u, u - self.ceil_u[b])
            sd = np.hypot(np.maximum(q, 0.0), np.maximum(qv, 0.0))
            sd += np.minimum(np.maximum(q, qv), 0.0)
            qh[:, b] = sd
        qh *= self.sign
        return qh, qh0


class Scene:
    """Fences (and the global altitude limits) projected on one vehicle's ``LocalFrame``.

    Built once per vehicle and frame (``project``); ``clearance`` is vectorised over points
    and fences. Column ``j`` of every result is ``names[j]``, laid out by
    ``scene_columns``: polygon fences, circle fences, then the altitude limits. A global
    altitude limit is an inclusion column whose horizontal region is the whole plane
    (``qh = −∞``) with the limit as its floor (minimum) or ceiling (maximum).
    """

    def __init__(self, frame: LocalFrame, fences: list[Fence], min_alt_m: float = NAN,
                 max_alt_m: float = NAN):
        self.frame = frame
        layout = scene_columns(fences, min_alt_m, max_alt_m)
        self.names: list[str] = [name for _, name, _ in layout]
        self.kinds: list[str] = [kind for _, _, kind in layout]  # inclusion | exclusion | altitude
        #: Index of each column's fence in the list given (-1 for an altitude limit).
        self.order: list[int] = [i for i, _, _ in layout]
        floor_u, ceil_u, sign = [], [], []
        poly_segs, circles = [], []
        for i, _, kind in layout:
            if i < 0:
                continue
            f = fences[i]
            floor_u.append(f.floor_up_m(frame))
            ceil_u.append(f.ceiling_up_m(frame))
            sign.append(1.0 if kind == "exclusion" else -1.0)
            if f.shape == "circle":
                e, n, _ = frame.to_enu(f.centre_deg[0], f.centre_deg[1], 0.0)
                circles.append((float(e), float(n), f.radius_m))
                continue
            segs = []
            for rings in f.polygons_deg:
                for ring in rings:
                    a = _ring_enu(ring, frame)
                    segs.append(np.hstack([a, np.roll(a, -1, axis=0)]))
            poly_segs.append(np.vstack(segs))
        if math.isfinite(min_alt_m):
            floor_u.append(min_alt_m - frame.alt0_m)
            ceil_u.append(math.inf)
            sign.append(-1.0)
        if math.isfinite(max_alt_m):
            floor_u.append(-math.inf)
            ceil_u.append(max_alt_m - frame.alt0_m)
            sign.append(-1.0)
        self.n_poly, self.n_circle = len(poly_segs), len(circles)
        self.n_fences = self.n_poly + self.n_circle
        self.floor_u = np.array(floor_u, dtype=float)
        self.ceil_u = np.array(ceil_u, dtype=float)
        #: +1 exclusion (clearance = sd), -1 inclusion and altitude limits (clearance = -sd).
        self.sign = np.array(sign, dtype=float)
        self._poly_segs = poly_segs
        c = np.array(circles, dtype=float).reshape(-1, 3)
        self._circle_e, self._circle_n, self._circle_r = c[:, 0].copy(), c[:, 1].copy(), c[:, 2].copy()
        self._all = _Columns(self, np.arange(self.size))
        self._narrow: dict[bytes, _Columns] = {}
        # Broad phase: per column, the exact horizontal signed distance at an anchor point.
        # It is 1-Lipschitz, so it bounds the horizontal distance anywhere; the vertical
        # one is exact and cheap. Anchors make ``bounded_clearance`` cheaper, never
        # different in its verdicts.
        self._anchor_e = np.zeros(self.size)
        self._anchor_n = np.zeros(self.size)
        self._anchor_qh = np.full(self.size, np.nan)  # NaN: no anchor yet
        self._anchor_qh[self.n_fences:] = -np.inf  # altitude limits: the whole plane
        # And the points and clearance bounds of the last call (a bound at any point
        # bounds the clearance at any other point, less their distance).
        self._prev_p: np.ndarray | None = None
        self._prev_lb: np.ndarray | None = None

    @property
    def size(self) -> int:
        return len(self.names)

    def horizontal_signed_distance(self, e: np.ndarray, n: np.ndarray) -> np.ndarray:
        """(K, F) signed horizontal distance to each fence's region (positive outside);
        altitude columns are −∞ (their region is the whole plane)."""
        e = np.asarray(e, dtype=float).reshape(-1)
        n = np.asarray(n, dtype=float).reshape(-1)
        return self._all.horizontal(e, n)

    def clearance(self, points_enu: np.ndarray) -> np.ndarray:
        """(K, F) distance of each point to each fence's violating region (≤ 0: violating).

        The extrusion of the horizontal signed distance ``qh`` by the altitude band's
        ``qv``: ``sd = |(max(qh,0), max(qv,0))| + min(max(qh,qv), 0)``, exact, so a sphere
        of radius r at a point reaches the violating region iff its clearance is ≤ r.
        """
        p = np.asarray(points_enu, dtype=float).reshape(-1, 3)
        return self._all.clearance(p)[0]

    def bounded_clearance(self, points_enu: np.ndarray, thresholds_m: np.ndarray,
                          force: np.ndarray | None = None) -> tuple[np.ndarray, bool]:
        """(K, F) clearances, exact wherever they can be ``<= thresholds_m`` (K,), and
        whether any column needed the exact computation.

        Broad phase: from each column's anchor, ``|qh(p) - qh(anchor)| <= |p - anchor|``
        horizontally, and ``sd`` is non-decreasing in ``qh`` and ``qv``, so
        ``sign · sd(qh(anchor) − sign·δ, qv)`` bounds the clearance from below; so does the
        last call's bound at the same row less the distance its point moved (the
        clearance is 1-Lipschitz); the larger of the two is kept. A column
        whose bound exceeds the threshold at every point keeps that bound (it cannot
        change a verdict); the others, and those where ``force`` (bool, (F,)) is true,
        are computed exactly (narrow phase) at the first point, at every point where the
        bound of one of them is within its threshold and at the point before each such
        point (so a crossing is always interpolated between exact values); they become
        anchored at the first point.
        """
        p = np.asarray(points_enu, dtype=float).reshape(-1, 3)
        u = p[:, 2:3]
        delta = np.hypot(p[:, 0:1] - self._anchor_e, p[:, 1:2] - self._anchor_n)
        q = self._anchor_qh - self.sign * delta
        qv = np.maximum(self.floor_u - u, u - self.ceil_u)
        lb = np.hypot(np.maximum(q, 0.0), np.maximum(qv, 0.0))
        lb += np.minimum(np.maximum(q, qv), 0.0)
        lb *= self.sign
        if self._prev_p is not None and self._prev_p.shape == p.shape:
            # The last update's bounds, each moved by how far its point moved (a
            # turn or a new prediction can move a horizon a lot; fmax keeps the best).
            w = p - self._prev_p
            np.fmax(lb, self._prev_lb - np.sqrt((w * w).sum(axis=1))[:, None], out=lb)
        close = ~(lb > np.asarray(thresholds_m, dtype=float)[:, None])  # NaN: close
        near = close.any(axis=0)
        if force is not None:
            near |= force
        if not near.any():
            self._remember(p, lb)
            return lb, False
        # Past half the columns, one pass over all is cheaper than a new subset.
        cols = self._all if 2 * np.count_nonzero(near) > self.size else self._columns(near)
        # Points: the first, those some column may be close at, and the point before each
        # of those (the bracket of an interpolated crossing).
        need = close[:, cols.cols].any(axis=1)
        need[:-1] |= need[1:]
        need[0] = True
        if need.all():
            exact, qh0 = cols.clearance(p)
            lb[:, cols.cols] = exact
        else:
            rows = np.flatnonzero(need)
            exact, qh0 = cols.clearance(p[rows])
            lb[np.ix_(rows, cols.cols)] = exact
        self._anchor_e[cols.cols] = p[0, 0]
        self._anchor_n[cols.cols] = p[0, 1]
        self._anchor_qh[cols.cols] = qh0
        self._remember(p, lb)
        return lb, True

    def _remember(self, p: np.ndarray, lb: np.ndarray) -> None:
        self._prev_p = p.copy()
        self._prev_lb = lb.copy()  # the caller may fold columns of the one it gets

    def _columns(self, near: np.ndarray) -> _Columns:
        key = near.tobytes()
        cols = self._narrow.get(key)
        if cols is None:
            if len(self._narrow) > 256:
                self._narrow.clear()
            cols = self._narrow[key] = _Columns(self, np.flatnonzero(near))
        return cols

    def breach_types(self, point_enu: np.ndarray, clearance: np.ndarray | None = None) -> np.ndarray:
        """(F,) FENCE_STATUS breach type of one point against each column (0 when compliant).

        Boundary (3) for an exclusion fence entered and for an inclusion fence left
        sideways; minimum (1) / maximum (2) altitude for an inclusion fence left through
        its floor / ceiling, and for the global altitude limits.
        """
        p = np.asarray(point_enu, dtype=float).reshape(1, 3)
        c = self.clearance(p)[0] if clearance is None else clearance
        violating = c <= EDGE_TOLERANCE_M
        out = np.where(violating, BREACH_BOUNDARY, BREACH_NONE)
        if not violating.any():
            return out
        qh = self.horizontal_signed_distance(p[:, 0], p[:, 1])[0]
        u = p[0, 2]
        incl = violating & (self.sign < 0) & (qh < -EDGE_TOLERANCE_M)
        out = np.where(incl & (u < self.floor_u + EDGE_TOLERANCE_M), BREACH_MINALT, out)
        out = np.where(incl & (u > self.ceil_u - EDGE_TOLERANCE_M), BREACH_MAXALT, out)
        return out


def project(fences: list[Fence], frame: LocalFrame, min_alt_m: float = NAN,
            max_alt_m: float = NAN) -> Scene:
    """The ``Scene`` of ``fences`` on ``frame`` with the global AMSL altitude limits."""
    return Scene(frame, list(fences), min_alt_m, max_alt_m)


def violates(fence: Fence, frame: LocalFrame, points_enu: np.ndarray) -> np.ndarray:
    """(K,) whether each point violates ``fence`` (on the edge counts as violating)."""
    return project([fence], frame).clearance(points_enu)[:, 0] <= EDGE_TOLERANCE_M


__all__ = [
    "Fence", "Scene", "load_fences", "parse_fences", "describe", "project", "violates", "scene_columns",
    "circle_fence", "polygon_fence", "EDGE_TOLERANCE_M", "BREACH_NONE", "BREACH_MINALT",
    "BREACH_MAXALT", "BREACH_BOUNDARY",
]
