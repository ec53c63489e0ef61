"""Geometry properties (Hypothesis + shapely): verdicts do not depend on where or how the
scene is placed, containment and distance agree with shapely, and ArduPilot's awkward
cases (either winding, points on and beside edges, the antimeridian) are handled."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from shapely.geometry import Point, Polygon

from alerts.fences import EDGE_TOLERANCE_M, circle_fence, polygon_fence, project, violates
from alerts.rules import assess
from monitor.geo import LocalFrame

H = np.round(np.arange(1, 21) * 0.5, 1)
SLACK = 1e-6  # verdicts are compared only where no value is this close to a threshold


@st.composite
def star_polygons(draw, max_vertices: int = 12, scale: float = 500.0):
    """A simple (star-shaped about its centre), often non-convex polygon in ENU metres."""
    n = draw(st.integers(3, max_vertices))
    gaps = np.array(draw(st.lists(st.floats(0.1, 1.0), min_size=n, max_size=n)))
    angles = np.cumsum(gaps) / gaps.sum() * 2 * math.pi
    radii = np.array(draw(st.lists(st.floats(0.2 * scale, scale), min_size=n, max_size=n)))
    cx, cy = draw(st.floats(-1000, 1000)), draw(st.floats(-1000, 1000))
    xy = np.stack([cx + radii * np.cos(angles), cy + radii * np.sin(angles)], axis=1)
    if draw(st.booleans()):
        xy = xy[::-1]  # clockwise
    poly = Polygon(xy)
    assume(poly.is_valid and poly.area > 1.0)
    return xy


def fence_on(local: LocalFrame, xy: np.ndarray, kind: str, **kw):
    lat, lon, _ = local.to_geodetic(xy[:, 0], xy[:, 1], 0.0)
    return polygon_fence("p", kind, list(zip(lat.tolist(), lon.tolist())), **kw)


def points_near(draw, xy: np.ndarray, k: int) -> np.ndarray:
    lo, hi = xy.min(axis=0) - 200, xy.max(axis=0) + 200
    e = draw(st.lists(st.floats(lo[0], hi[0]), min_size=k, max_size=k))
    n = draw(st.lists(st.floats(lo[1], hi[1]), min_size=k, max_size=k))
    u = draw(st.lists(st.floats(0, 200), min_size=k, max_size=k))
    return np.stack([e, n, u], axis=1)


FRAMES = st.builds(LocalFrame, st.floats(-70, 70), st.floats(-180, 179.999), st.floats(-100, 3000))


@settings(max_examples=150)
@given(xy=star_polygons(), frame=FRAMES, kind=st.sampled_from(["inclusion", "exclusion"]), data=st.data())
def test_containment_and_distance_agree_with_shapely(xy, frame, kind, data):
    pts = points_near(data.draw, xy, 25)
    fence = fence_on(frame, xy, kind)
    clearance = project([fence], frame).clearance(pts)[:, 0]
    poly = Polygon(xy)
    for p, c in zip(pts, clearance):
        pt = Point(p[0], p[1])
        d = poly.exterior.distance(pt)
        assert abs(abs(c) - d) < 1e-6 * max(1.0, d)
        if d > SLACK:
            inside = poly.contains(pt)
            assert (c <= EDGE_TOLERANCE_M) == (inside if kind == "exclusion" else not inside)


def _transform(xy: np.ndarray, angle: float, shift: np.ndarray) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return xy @ rot.T + shift


@settings(max_examples=120)
@given(xy=star_polygons(scale=300), data=st.data(), angle=st.floats(0, 2 * math.pi),
       shift_e=st.floats(-3000, 3000), shift_n=st.floats(-3000, 3000), frame=FRAMES, other=FRAMES,
       kind=st.sampled_from(["inclusion", "exclusion"]))
def test_verdicts_unchanged_when_the_scene_is_translated_or_rotated(xy, data, angle, shift_e, shift_n, frame,
                                                                       other, kind):
    p0 = points_near(data.draw, xy, 1)[0]
    v = np.array([data.draw(st.floats(-30, 30)), data.draw(st.floats(-30, 30)), data.draw(st.floats(-3, 3))])
    centres = p0 + H[:, None] * v
    radii = 1.0 + data.draw(st.floats(0, 3)) * H
    shift = np.array([shift_e, shift_n])

    def verdict(fr: LocalFrame, poly_xy: np.ndarray, p: np.ndarray, c: np.ndarray):
        mast = circle_fence("c", "exclusion", *_geo(fr, poly_xy[0]), 40.0)
        scene = project([fence_on(fr, poly_xy, kind), mast], fr)
        a = assess(scene, p, H, c, radii, margin_m=2.0)
        cl = scene.clearance(np.vstack([p, c]))
        return a, cl

    a1, cl1 = verdict(frame, xy, p0, centres)
    # The same scene rotated and translated on the plane, placed elsewhere on Earth.
    xy2 = _transform(xy, angle, shift)
    p2 = np.r_[_transform(p0[None, :2], angle, shift)[0], p0[2]]
    c2 = np.c_[_transform(centres[:, :2], angle, shift), centres[:, 2]]
    a2, cl2 = verdict(other, xy2, p2, c2)
    assert np.allclose(cl1, cl2, atol=1e-6, rtol=1e-9)
    # Verdicts are compared away from the thresholds, where rounding could tip them.
    g = cl1[1:] - radii[:, None]
    near = np.concatenate([cl1.ravel(), g.ravel(), cl1.ravel() - 2.0, g.ravel() - 2.0])
    assume(np.min(np.abs(near)) > SLACK)
    assert list(a1.observed) == list(a2.observed)
    assert list(a1.held) == list(a2.held)
    both = np.isfinite(a1.time_to_breach_s)
    assert list(both) == list(np.isfinite(a2.time_to_breach_s))
    assert np.allclose(a1.time_to_breach_s[both], a2.time_to_breach_s[both], atol=1e-6)


def _geo(frame: LocalFrame, en: np.ndarray) -> tuple[float, float]:
    lat, lon, _ = frame.to_geodetic(en[0], en[1], 0.0)
    return float(lat), float(lon)


@settings(max_examples=80)
@given(xy=star_polygons(), frame=FRAMES, kind=st.sampled_from(["inclusion", "exclusion"]), data=st.data())
def test_either_winding_order_gives_the_same_verdicts(xy, frame, kind, data):
    pts = points_near(data.draw, xy, 20)
    a = project([fence_on(frame, xy, kind)], frame).clearance(pts)
    b = project([fence_on(frame, xy[::-1], kind)], frame).clearance(pts)
    assert np.allclose(a, b, atol=1e-9)


@settings(max_examples=80)
@given(xy=star_polygons(), frame=FRAMES, data=st.data())
def test_points_on_edges_and_vertices_violate_both_kinds_and_beside_them_the_side_decides(xy, frame, data):
    i = data.draw(st.integers(0, len(xy) - 1))
    a, b = xy[i], xy[(i + 1) % len(xy)]
    s = data.draw(st.floats(0, 1))
    on = a + s * (b - a)
    pts = np.array([[on[0], on[1], 10.0], [a[0], a[1], 10.0]])  # on an edge, on a vertex
    for kind in ("inclusion", "exclusion"):
        assert violates(fence_on(frame, xy, kind), frame, pts).all()
    # 5 cm beside the middle of the edge, on both sides.
    mid = 0.5 * (a + b)
    normal = np.array([-(b - a)[1], (b - a)[0]]) / np.linalg.norm(b - a)
    poly = Polygon(xy)
    for side in (+1, -1):
        q = mid + side * 0.05 * normal
        assume(poly.exterior.distance(Point(*q)) > 0.01)  # not near another edge
        inside = poly.contains(Point(*q))
        pt = np.array([[q[0], q[1], 10.0]])
        assert violates(fence_on(frame, xy, "inclusion"), frame, pt)[0] == (not inside)
        assert violates(fence_on(frame, xy, "exclusion"), frame, pt)[0] == inside


# --------------------------------------------------------------------------- fixed awkward cases


def test_polygon_crossing_the_antimeridian():
    # A 0.2° × 0.2° keep-out square straddling 180° longitude, vertices written as a
    # ground station would: +179.9 and -179.9.
    verts = [(-16.9, 179.9), (-16.9, -179.9), (-17.1, -179.9), (-17.1, 179.9)]
    fence = polygon_fence("dateline", "exclusion", verts)
    frame = LocalFrame(-17.0, 179.95, 0.0)
    e, n, _ = frame.to_enu(np.array([-17.0, -17.0, -17.0, -17.0]), np.array([179.95, -179.95, 180.0, 179.8]), 0.0)
    pts = np.stack([e, n, np.zeros(4)], axis=1)
    assert list(violates(fence, frame, pts)) == [True, True, True, False]
    scene = project([fence], frame)
    width = scene.clearance(np.array([[0.0, 0.0, 0.0]]))[0, 0]
    assert width == pytest.approx(-0.05 * math.radians(1) * 6378137 * math.cos(math.radians(17)), rel=0.01)
    # The same square, expressed with a frame on the other side of the line.
    frame2 = LocalFrame(-17.0, -179.95, 0.0)
    e2, n2, _ = frame2.to_enu(-17.0, 179.95, 0.0)
    assert violates(fence, frame2, np.array([[float(e2), float(n2), 0.0]]))[0]
    assert not violates(fence, frame2, np.array([[float(e2) - 30000.0, float(n2), 0.0]]))[0]


def test_arducopter_style_cases_on_a_square():
    # ArduPilot's AP_Math polygon tests: a square, points inside, outside, on edges, on
    # vertices and a ray through a vertex; either winding.
    frame = LocalFrame(-35.36, 149.16, 580.0)
    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    cases = {  # point: violates inclusion, violates exclusion
        (5.0, 5.0): (False, True), (15.0, 5.0): (True, False), (-5.0, 10.0): (True, False),
        (5.0, 0.0): (True, True), (10.0, 10.0): (True, True), (0.0, 5.0): (True, True),
        (-1.0, 0.0): (True, False),  # a ray through a vertex: counted once
        (5.0, 10.0 - 1e-3): (False, True), (5.0, 10.0 + 1e-3): (True, False),
    }
    pts = np.array([[e, n, 0.0] for e, n in cases])
    for xy in (sq, sq[::-1], np.roll(sq, 1, axis=0)):
        got_in = violates(fence_on(frame, xy, "inclusion"), frame, pts)
        got_out = violates(fence_on(frame, xy, "exclusion"), frame, pts)
        assert list(zip(got_in, got_out)) == list(cases.values())


def test_concave_polygon_ray_along_an_edge():
    # A "U" whose horizontal edges lie on the ray of the test point: the half-open rule.
    frame = LocalFrame(47.0, 8.0, 0.0)
    u = np.array([[0, 0], [30, 0], [30, 30], [20, 30], [20, 10], [10, 10], [10, 30], [0, 30]], float)
    poly = Polygon(u)
    fence = fence_on(frame, u, "exclusion")
    for e, n in [(-5, 10), (15, 10.0001), (15, 20), (25, 10), (35, 30), (5, 30 - 1e-4), (25, 0.5)]:
        inside = poly.contains(Point(e, n))
        on_edge = poly.exterior.distance(Point(e, n)) < 1e-6
        assert violates(fence, frame, np.array([[e, n, 0.0]]))[0] == (inside or on_edge)


@settings(max_examples=25)
@given(polys=st.lists(star_polygons(scale=150), min_size=1, max_size=4), data=st.data(),
       kinds=st.lists(st.sampled_from(["inclusion", "exclusion"]), min_size=4, max_size=4),
       ceiling=st.one_of(st.none(), st.floats(20, 150)))
def test_broad_phase_never_changes_a_verdict(polys, data, kinds, ceiling):
    """A scene reused over a flight (anchored bounds) says exactly what a fresh one says."""
    frame = LocalFrame(47.0, 8.0, 400.0)
    extra = {} if ceiling is None else {"ceiling_m": ceiling, "frame": "home"}
    fences = [fence_on(frame, xy, kinds[i], **extra) for i, xy in enumerate(polys)]
    fences.append(circle_fence("c", "exclusion", *_geo(frame, polys[0][0]), 30.0))
    persistent = project(fences, frame, max_alt_m=400.0 + 120.0)
    p = np.array([data.draw(st.floats(-800, 800)), data.draw(st.floats(-800, 800)), 60.0])
    v = np.array([data.draw(st.floats(-25, 25)), data.draw(st.floats(-25, 25)), 0.0])
    radii = 1.0 + H
    for _ in range(20):
        v = v + np.array([data.draw(st.floats(-3, 3)), data.draw(st.floats(-3, 3)), data.draw(st.floats(-1, 1))])
        p = p + v
        centres = p + H[:, None] * v
        a = assess(persistent, p, H, centres, radii, margin_m=2.0)
        b = assess(project(fences, frame, max_alt_m=520.0), p, H, centres, radii, margin_m=2.0)
        assert list(a.observed) == list(b.observed)
        assert list(a.held) == list(b.held)
        assert np.array_equal(np.isnan(a.time_to_breach_s), np.isnan(b.time_to_breach_s))
        assert np.allclose(a.time_to_breach_s, b.time_to_breach_s, equal_nan=True)
        exact = b.observed > 0
        assert np.allclose(a.clearance_m[exact], b.clearance_m[exact])
        assert np.all(a.clearance_m <= b.clearance_m + 1e-9)  # bounds are lower bounds
