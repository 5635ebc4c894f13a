"""Map-app routes that are not what they claim: errors naming the file and where in it."""
import json

import numpy as np
import pytest

from urbanvla_jax.route import geo

GPX = ('<?xml version="1.0"?><gpx version="1.1" creator="t" xmlns="http://www.topografix.com/GPX/1/1">'
       '<trk><name>{name}</name><trkseg><trkpt lat="48.1" lon="11.5"/><trkpt lat="48.1001" lon="11.5"/>'
       '</trkseg></trk></gpx>')


def test_a_gpx_that_is_not_utf8_names_the_file_and_the_byte(tmp_path):
    path = tmp_path / "walk.gpx"
    path.write_bytes(GPX.format(name="Stra\xdfe").encode("latin-1"))       # 0xdf: not UTF-8
    with pytest.raises(ValueError, match=r"route .*walk.gpx: not UTF-8 text \(byte 0xdf at offset \d+\); "
                                         r"expected a UTF-8 GPX file"):
        geo.load_route(path)
    path.write_bytes(GPX.format(name="Stra\xdfe").encode("utf-8"))
    np.testing.assert_allclose(geo.load_route(path).points, [[48.1, 11.5, 0.0], [48.1001, 11.5, 0.0]])


def _feature(geometry, properties=None):
    return {"type": "Feature", "geometry": geometry, "properties": properties or {}}


LINE = _feature({"type": "LineString", "coordinates": [[11.5, 48.1], [11.5, 48.1001, 3.0]]})


@pytest.mark.parametrize("features, problem", [
    ([_feature({"type": "LineString", "coordinates": [11.5, 48.1, 11.5, 48.1001]})],
     r"features\[0\].geometry.coordinates\[0\]: expected a position \[longitude, latitude\(, altitude\)\] "
     r"of numbers, got 11.5"),
    ([LINE, "a string"], r"features\[1\]: expected a Feature object, got str"),
    ([_feature({"type": "MultiLineString", "coordinates": [[11.5, 48.1], [11.5, 48.2]]})],
     r"features\[0\].geometry.coordinates\[0\]\[0\]: expected a position .* got 11.5"),
    ([LINE, _feature({"type": "Point", "coordinates": "11.5,48.1"}, {"maneuver": "turn left"})],
     r"features\[1\].geometry.coordinates: expected a position .* got \"11.5,48.1\""),
    ([_feature(["LineString"])], r"features\[0\].geometry: expected an object, got list"),
])
def test_malformed_geojson_names_the_file_and_the_feature(tmp_path, features, problem):
    path = tmp_path / "route.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": features}))
    with pytest.raises(ValueError, match=r"route .*route.geojson: " + problem):
        geo.load_route(path)


def test_geojson_that_is_not_a_feature_collection_or_not_utf8(tmp_path):
    path = tmp_path / "route.geojson"
    path.write_text(json.dumps({"type": "FeatureCollection", "features": "none"}))
    with pytest.raises(ValueError, match=r"route .*route.geojson: features: expected a list, got str"):
        geo.load_route(path)
    path.write_text(json.dumps([LINE]))
    with pytest.raises(ValueError, match=r"route .*route.geojson: expected a GeoJSON object, got list"):
        geo.load_route(path)
    latin = b'{"type": "Feature", "properties": {"name": "Stra\xdfe"}}'
    path.write_bytes(latin)
    with pytest.raises(ValueError, match=rf"route .*route.geojson: not UTF-8 text \(byte 0xdf at offset "
                                         rf"{latin.index(0xdf)}\)"):
        geo.load_route(path)
    turn = _feature({"type": "Point", "coordinates": [11.5, 48.1001]}, {"maneuver": "turn left"})
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [LINE, turn]}))
    route = geo.load_route(path)
    np.testing.assert_allclose(route.points, [[48.1, 11.5, 0.0], [48.1001, 11.5, 3.0]])
    assert route.turns == ((48.1001, 11.5, "left"),)
