"""Fence files: both formats parse into the same model, every validation error is one line."""

from __future__ import annotations

import copy
import json
import math
from pathlib import Path

import numpy as np
import pytest

from alerts.fences import (BREACH_BOUNDARY, BREACH_MAXALT, BREACH_MINALT, BREACH_NONE, Fence,
                           circle_fence, describe, load_fences, parse_fences, polygon_fence, project,
                           violates)
from monitor.errors import FenceError, InputError, MonitorError
from monitor.geo import LocalFrame

ROOT = Path(__file__).resolve().parents[1]
HOME = LocalFrame(47.397742, 8.545594, 488.0)


def lonlat(e: float, n: float) -> list[float]:
    lat, lon, _ = HOME.to_geodetic(e, n, 0.0)
    return [float(lon), float(lat)]


def latlon(e: float, n: float) -> list[float]:
    lon, lat = lonlat(e, n)
    return [lat, lon]


def square(e0: float, n0: float, size: float, closed: bool = True) -> list[list[float]]:
    ring = [lonlat(e0, n0), lonlat(e0 + size, n0), lonlat(e0 + size, n0 + size), lonlat(e0, n0 + size)]
    return ring + [ring[0]] if closed else ring


def feature(geometry: dict, **props) -> dict:
    return {"type": "Feature", "properties": props, "geometry": geometry}


def collection(*features: dict) -> dict:
    return {"type": "FeatureCollection", "features": list(features)}


def write(tmp_path: Path, data, name: str = "fences.geojson") -> str:
    path = tmp_path / name
    path.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(path)


VALID = collection(
    feature({"type": "Polygon", "coordinates": [square(-500, -500, 1000)]},
            name="area", type="inclusion", ceiling_m=120, frame="home"),
    feature({"type": "Polygon", "coordinates": [square(100, 100, 50)]}, name="roof", type="keep_out"),
    feature({"type": "Point", "coordinates": lonlat(-200, 0)}, name="mast", type="exclusion", radius_m=30,
            floor_m=500, ceiling_m=600, frame="amsl"),
    feature({"type": "MultiPolygon", "coordinates": [[square(-300, -300, 40)], [square(-200, -300, 40)]]},
            name="two yards", type="keep_in"),
)


# --------------------------------------------------------------------------- parsing


def test_geojson_parses_polygons_multipolygons_circles_and_synonyms(tmp_path):
    fences = load_fences(write(tmp_path, VALID))
    assert [f.name for f in fences] == ["area", "roof", "mast", "two yards"]
    assert [f.kind for f in fences] == ["inclusion", "exclusion", "exclusion", "inclusion"]
    assert [f.shape for f in fences] == ["polygon", "polygon", "circle", "polygon"]
    area, roof, mast, yards = fences
    assert len(area.vertices_deg) == 4  # the closing vertex is dropped
    assert area.vertices_deg[0] == pytest.approx(tuple(reversed(square(-500, -500, 1000)[0])))
    assert area.frame == "home" and area.ceiling_m == 120 and math.isnan(area.floor_m)
    assert mast.radius_m == 30 and mast.frame == "amsl" and (mast.floor_m, mast.ceiling_m) == (500, 600)
    assert mast.centre_deg == pytest.approx(tuple(reversed(lonlat(-200, 0))))
    assert len(yards.polygons_deg) == 2
    assert isinstance(area, Fence)


def test_single_feature_and_unclosed_rings_and_default_names(tmp_path):
    data = feature({"type": "Polygon", "coordinates": [square(0, 0, 10, closed=False)]}, type="exclusion")
    (f,) = load_fences(write(tmp_path, data))
    assert f.name == "exclusion 0" and len(f.vertices_deg) == 4


def test_polygon_with_hole(tmp_path):
    data = collection(feature({"type": "Polygon", "coordinates": [square(0, 0, 100), square(40, 40, 20)]},
                              name="ring", type="exclusion"))
    (f,) = load_fences(write(tmp_path, data))
    scene = project([f], HOME)
    c = scene.clearance(np.array([[50.0, 50.0, 0.0], [10.0, 10.0, 0.0], [200.0, 0.0, 0.0]]))[:, 0]
    assert c[0] == pytest.approx(10.0)  # in the hole: 10 m from its edge
    assert c[1] < 0 and c[2] > 0


def test_qgc_plan_parses_polygons_and_circles(tmp_path):
    plan = json.loads((ROOT / "deploy" / "fences" / "example.plan").read_text())
    fences = load_fences(write(tmp_path, plan, "mission.plan"))
    assert [(f.name, f.kind, f.shape) for f in fences] == [
        ("polygon 0", "inclusion", "polygon"), ("polygon 1", "exclusion", "polygon"),
        ("circle 0", "exclusion", "circle")]
    assert fences[2].radius_m == 150
    lat, lon = fences[2].centre_deg
    assert -90 <= lat <= 90 and 8 < lon < 9  # [lat, lon] order, unlike GeoJSON


def test_format_is_chosen_by_content_not_name(tmp_path):
    path = write(tmp_path, VALID, "fences.plan")
    assert len(load_fences(path)) == 4
    plan = json.loads((ROOT / "deploy" / "fences" / "example.plan").read_text())
    assert len(load_fences(write(tmp_path, plan, "x.geojson"))) == 3


@pytest.mark.parametrize("name", ["example.geojson", "example.plan"])
def test_shipped_examples_validate(name):
    fences = load_fences(str(ROOT / "deploy" / "fences" / name))
    assert fences
    text = describe(fences)
    assert all(f.name in text for f in fences)


def test_describe_says_what_was_understood(tmp_path):
    text = describe(load_fences(write(tmp_path, VALID)))
    assert text.splitlines()[0] == "4 fences:"
    assert "inclusion 'area': polygon 4 vertices" in text
    assert "ceiling 120 m above home" in text
    assert "exclusion 'mast': circle" in text and "radius 30 m" in text
    assert "floor 500 m, ceiling 600 m AMSL" in text
    assert describe([]) == "no fences"


def test_parse_fences_takes_a_decoded_document():
    fences = parse_fences(VALID, "inline")
    assert [f.source for f in fences][:2] == ["inline: feature 0 ('area')", "inline: feature 1 ('roof')"]
    with pytest.raises(FenceError, match="^inline: feature 1 \\('roof'\\): unknown type"):
        parse_fences(_mutated(_set(1, type="fence")), "inline")


def test_empty_collection_and_plan_without_fence(tmp_path):
    assert load_fences(write(tmp_path, collection())) == []
    assert load_fences(write(tmp_path, {"fileType": "Plan", "mission": {}}, "m.plan")) == []


# --------------------------------------------------------------------------- validation


def _mutated(mutate) -> dict:
    data = copy.deepcopy(VALID)
    mutate(data["features"])
    return data


def _set(index: int, **props):
    def go(features):
        features[index]["properties"].update(props)
    return go


def _geom(index: int, geometry: dict):
    def go(features):
        features[index]["geometry"] = geometry
    return go


BOWTIE = [lonlat(0, 0), lonlat(100, 100), lonlat(100, 0), lonlat(0, 100), lonlat(0, 0)]
CASES = {
    "two vertices": (_geom(1, {"type": "Polygon", "coordinates": [[lonlat(0, 0), lonlat(10, 0), lonlat(0, 0)]]}),
                     "feature 1 ('roof'): polygon ring 0 has 2 distinct vertices (at least 3 needed)"),
    "self-intersecting": (_geom(1, {"type": "Polygon", "coordinates": [BOWTIE]}),
                          "feature 1 ('roof'): polygon ring 0 intersects itself"),
    "collinear": (_geom(1, {"type": "Polygon", "coordinates": [[lonlat(0, 0), lonlat(10, 0), lonlat(20, 0)]]}),
                  "feature 1 ('roof'): polygon ring 0 has no area"),
    "latitude": (_geom(1, {"type": "Polygon", "coordinates": [[[8.5, 47.0], [8.6, 95.0], [8.6, 47.1]]]}),
                 "feature 1 ('roof'): polygon ring 0 vertex 1: latitude 95 out of range"),
    "longitude": (_geom(2, {"type": "Point", "coordinates": [181.0, 47.0]}),
                  "feature 2 ('mast'): the point: longitude 181 out of range"),
    "floor above ceiling": (_set(2, floor_m=700), "feature 2 ('mast'): floor_m 700 is not below ceiling_m 600"),
    "unknown type": (_set(1, type="keep_around"), "feature 1 ('roof'): unknown type 'keep_around'"),
    "missing type": (_set(1, type=None), "feature 1 ('roof'): missing type"),
    "no radius": (_set(2, radius_m=None), "feature 2 ('mast'): circle (Point) without a positive radius_m"),
    "zero radius": (_set(2, radius_m=0), "feature 2 ('mast'): circle (Point) without a positive radius_m"),
    "negative radius": (_set(2, radius_m=-5), "feature 2 ('mast'): circle (Point) without a positive radius_m"),
    "unknown frame": (_set(0, frame="agl"), "feature 0 ('area'): unknown frame 'agl'"),
    "altitude without frame": (_set(0, frame=None), "feature 0 ('area'): floor_m/ceiling_m given without frame"),
    "non-numeric ceiling": (_set(0, ceiling_m="high"), "feature 0 ('area'): ceiling_m must be a number"),
    "line string": (_geom(1, {"type": "LineString", "coordinates": [lonlat(0, 0), lonlat(1, 1)]}),
                    "feature 1 ('roof'): unsupported geometry 'LineString'"),
    "bad position": (_geom(1, {"type": "Polygon", "coordinates": [[[8.5], [8.6, 47.0], [8.6, 47.1]]]}),
                     "feature 1 ('roof'): polygon ring 0 vertex 0 is not a [lon, lat] position"),
    "no geometry": (_geom(1, None), "feature 1 ('roof'): no geometry"),
    "hole outside": (_geom(1, {"type": "Polygon", "coordinates": [square(0, 0, 10), square(50, 50, 10)]}),
                     "feature 1 ('roof'): polygon is not a valid polygon"),
    "overlapping parts": (_geom(3, {"type": "MultiPolygon",
                                    "coordinates": [[square(0, 0, 40)], [square(20, 20, 40)]]}),
                          "feature 3 ('two yards'): parts overlap or touch"),
    "duplicate name": (_set(1, name="area"), "feature 1 ('area'): duplicate name 'area' (also feature 0 ('area'))"),
}


@pytest.mark.parametrize("mutate, expected", CASES.values(), ids=list(CASES))
def test_each_validation_error_is_one_line_naming_file_and_feature(tmp_path, mutate, expected):
    path = write(tmp_path, _mutated(mutate))
    with pytest.raises(FenceError) as e:
        load_fences(path)
    text = str(e.value)
    assert "\n" not in text
    assert text.startswith(f"{path}: ")
    assert expected in text
    assert isinstance(e.value, InputError) and isinstance(e.value, MonitorError)


PLAN_CASES = {
    "inclusion not bool": ({"polygons": [{"inclusion": "yes", "polygon": [latlon(0, 0), latlon(9, 0), latlon(0, 9)]}]},
                           "geoFence polygon 0 ('polygon 0'): inclusion must be true or false"),
    "two vertices": ({"polygons": [{"inclusion": False, "polygon": [latlon(0, 0), latlon(9, 0)]}]},
                     "geoFence polygon 0 ('polygon 0'): polygon has 2 distinct vertices"),
    "circle radius": ({"circles": [{"inclusion": False, "circle": {"center": latlon(0, 0), "radius": 0}}]},
                      "geoFence circle 0 ('circle 0'): circle without a positive radius"),
    "circle latitude": ({"circles": [{"inclusion": True, "circle": {"center": [91.0, 8.0], "radius": 10}}]},
                        "geoFence circle 0 ('circle 0'): center: latitude 91 out of range"),
    "bowtie": ({"polygons": [{"inclusion": True, "polygon": [latlon(0, 0), latlon(9, 9), latlon(9, 0), latlon(0, 9)]}]},
               "geoFence polygon 0 ('polygon 0'): polygon ring 0 intersects itself"),
    "version": ({"version": 1, "polygons": []}, "geoFence version 1 is not supported"),
}


@pytest.mark.parametrize("geofence, expected", PLAN_CASES.values(), ids=list(PLAN_CASES))
def test_plan_validation_errors(tmp_path, geofence, expected):
    data = {"fileType": "Plan", "geoFence": {"version": 2, **geofence}}
    path = write(tmp_path, data, "bad.plan")
    with pytest.raises(FenceError, match="^" + path) as e:
        load_fences(path)
    assert expected in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("content, expected", [
    ("{not json", "not JSON"), ("[1, 2]", "neither a GeoJSON FeatureCollection nor a QGroundControl .plan"),
    ('{"type": "FeatureCollection"}', "FeatureCollection without a 'features' list"),
], ids=["not-json", "not-fences", "no-features"])
def test_unreadable_documents(tmp_path, content, expected):
    path = write(tmp_path, content)
    with pytest.raises(FenceError, match=expected):
        load_fences(path)


def test_missing_file():
    with pytest.raises(FenceError, match="cannot read"):
        load_fences("/nonexistent/fences.geojson")


def test_fences_built_in_code_are_checked():
    with pytest.raises(FenceError, match="positive radius"):
        circle_fence("c", "exclusion", 47.0, 8.0, 0.0)
    with pytest.raises(FenceError, match="kind"):
        circle_fence("c", "keep_around", 47.0, 8.0, 10.0)
    with pytest.raises(FenceError, match="not below"):
        circle_fence("c", "exclusion", 47.0, 8.0, 10.0, floor_m=10, ceiling_m=5)


# --------------------------------------------------------------------------- geometry


def test_altitude_frames_and_breach_types():
    frame = LocalFrame(47.0, 8.0, 400.0)  # first fix at 400 m AMSL = home
    home_fence = circle_fence("home band", "inclusion", 47.0, 8.0, 100.0, floor_m=10, ceiling_m=120, frame="home")
    amsl_fence = circle_fence("amsl band", "inclusion", 47.0, 8.0, 100.0, floor_m=410, ceiling_m=520, frame="amsl")
    keep_out = circle_fence("tower", "exclusion", 47.0, 8.0, 20.0, ceiling_m=450, frame="amsl")
    scene = project([home_fence, amsl_fence, keep_out], frame, min_alt_m=405.0, max_alt_m=600.0)
    assert scene.names == ["home band", "amsl band", "tower", "min altitude", "max altitude"]
    inside = scene.clearance(np.array([50.0, 0.0, 60.0]))[0]
    assert inside[:2] == pytest.approx([50.0, 50.0])  # 50 m from the edge, 50 m from floor/ceiling
    assert inside[2] == pytest.approx(math.hypot(30.0, 10.0))  # 30 m beside, 10 m above the rim
    assert inside[3:] == pytest.approx([55.0, 140.0])
    assert list(scene.breach_types(np.array([50.0, 0.0, 60.0]))) == [BREACH_NONE] * 5
    assert list(scene.breach_types(np.array([50.0, 0.0, 5.0])))[:2] == [BREACH_MINALT, BREACH_MINALT]
    assert list(scene.breach_types(np.array([50.0, 0.0, 3.0])))[3] == BREACH_MINALT
    above = scene.breach_types(np.array([50.0, 0.0, 250.0]))
    assert list(above) == [BREACH_MAXALT, BREACH_MAXALT, BREACH_NONE, BREACH_NONE, BREACH_MAXALT]
    assert list(scene.breach_types(np.array([150.0, 0.0, 60.0])))[:2] == [BREACH_BOUNDARY] * 2
    assert scene.breach_types(np.array([0.0, 5.0, 20.0]))[2] == BREACH_BOUNDARY
    assert scene.breach_types(np.array([0.0, 5.0, 80.0]))[2] == BREACH_NONE  # above the tower


def test_extrusion_distance_is_euclidean_to_the_volume_corner():
    frame = LocalFrame(47.0, 8.0, 0.0)
    f = circle_fence("c", "exclusion", 47.0, 8.0, 10.0, ceiling_m=50.0, frame="home")
    c = project([f], frame).clearance(np.array([[13.0, 0.0, 54.0]]))[0, 0]
    assert c == pytest.approx(5.0)  # (3, 4) from the rim of the top face


def test_on_the_edge_is_a_breach_for_both_kinds():
    frame = LocalFrame(10.0, 20.0, 0.0)
    lat, lon, _ = frame.to_geodetic(np.array([0.0, 100.0, 100.0, 0.0]), np.array([0.0, 0.0, 100.0, 100.0]), 0.0)
    verts = list(zip(lat, lon))
    on_edge = np.array([[50.0, 0.0, 0.0], [100.0, 30.0, 0.0], [0.0, 0.0, 0.0]])  # mid-edge, mid-edge, vertex
    assert violates(polygon_fence("in", "inclusion", verts), frame, on_edge).all()
    assert violates(polygon_fence("out", "exclusion", verts), frame, on_edge).all()
    beside = np.array([[50.0, -0.01, 0.0], [50.0, 0.01, 0.0]])
    assert list(violates(polygon_fence("in", "inclusion", verts), frame, beside)) == [True, False]
    assert list(violates(polygon_fence("out", "exclusion", verts), frame, beside)) == [False, True]


# --------------------------------------------------------------------------- uavmon fence check


def test_fence_check_prints_what_it_understood(capsys):
    from monitor.cli import main

    path = str(ROOT / "deploy" / "fences" / "example.geojson")
    assert main(["fence", "check", path]) == 0
    out = capsys.readouterr().out
    assert out.startswith(f"{path}: 5 fences:") and "exclusion 'airport'" in out


def test_fence_check_bad_file_is_one_line_and_exit_2(tmp_path, capsys):
    from monitor.cli import main

    path = write(tmp_path, _mutated(_set(2, radius_m=-1)))
    assert main(["fence", "check", path]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "feature 2 ('mast'): circle (Point) without a positive radius_m" in err
