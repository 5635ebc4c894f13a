"""Real-world positions into the policy's frame: WGS-84 routes (GPX, GeoJSON) and GNSS (NMEA) in ENU.

The world frame of a drive is a local east-north-up tangent plane at an origin (latitude,
longitude, altitude; by default the route's first point): x east, y north, metres (pymap3d's
``geodetic2enu``). Yaw is counter-clockwise from east, radians, so a GNSS course over ground
(degrees clockwise from true north) c is the yaw pi/2 - radians(c).

* ``load_route``: a map app's export. GPX: the first track's points (else the first route's);
  route points whose name or description says "left" / "right" are the app's turns. GeoJSON:
  the first LineString (or MultiLineString) feature; Point features with a ``maneuver`` (or
  ``instruction``) property naming left / right are the turns.
* ``parse_sentence``: one NMEA sentence (GGA: position and fix quality; RMC: position,
  validity, course and speed) as a ``Fix``, or (HDT) a true heading; other sentences and invalid
  fixes give neither.
"""
from __future__ import annotations

import dataclasses
import datetime
import json
import math
from pathlib import Path

import gpxpy
import numpy as np
import pymap3d
import pynmea2

from urbanvla_jax.route.roadbook import Turn


@dataclasses.dataclass(frozen=True)
class Origin:
    """The ENU frame's origin: degrees, degrees, metres."""
    lat_deg: float
    lon_deg: float
    alt_m: float = 0.0


@dataclasses.dataclass(frozen=True)
class GeoRoute:
    """A route in WGS-84: (M, 3) latitude, longitude (degrees), altitude (metres); the app's turns
    as (latitude, longitude, direction)."""
    points: np.ndarray
    turns: tuple[tuple[float, float, str], ...] = ()

    def origin(self) -> Origin:
        lat, lon, alt = self.points[0]
        return Origin(float(lat), float(lon), float(alt))

    def enu(self, origin: Origin) -> tuple[np.ndarray, list[Turn] | None]:
        """((M, 2) route metres in the ENU frame of ``origin``, the turns at their ENU positions or
        None when the app gave none)."""
        xy = to_enu(self.points[:, 0], self.points[:, 1], self.points[:, 2], origin)
        turns = [Turn(direction, position_xy=tuple(to_enu(lat, lon, origin.alt_m, origin).tolist()))
                 for lat, lon, direction in self.turns]
        return xy, turns or None


def to_enu(lat_deg, lon_deg, alt_m, origin: Origin) -> np.ndarray:
    """(..., 2) east, north metres of WGS-84 positions in the ENU frame of ``origin``."""
    e, n, _ = pymap3d.geodetic2enu(np.asarray(lat_deg, np.float64), np.asarray(lon_deg, np.float64),
                                   np.asarray(alt_m, np.float64), origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack([np.asarray(e), np.asarray(n)], -1)


def _direction(text: str | None) -> str | None:
    words = (text or "").lower()
    if "left" in words and "right" not in words:
        return "left"
    if "right" in words and "left" not in words:
        return "right"
    return None


def _checked(points: list, path: Path) -> np.ndarray:
    array = np.asarray(points, np.float64)
    if array.ndim != 2 or len(array) < 2 or not np.all(np.isfinite(array)):
        raise ValueError(f"route {path}: expected at least 2 finite points, got {len(points)}")
    if np.any(np.abs(array[:, 0]) > 90) or np.any(np.abs(array[:, 1]) > 180):
        raise ValueError(f"route {path}: latitudes must be in [-90, 90] and longitudes in [-180, 180] degrees")
    return array


def _text(path: Path, what: str) -> str:
    """The file's text, decoded as UTF-8 (``ValueError`` naming the file and the first bad byte)."""
    data = path.read_bytes()
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ValueError(f"route {path}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start}); "
                         f"expected a UTF-8 {what} file") from None


def _gpx(path: Path) -> GeoRoute:
    text = _text(path, "GPX")
    try:
        gpx = gpxpy.parse(text)
    except gpxpy.gpx.GPXException as e:
        raise ValueError(f"route {path}: not a GPX file ({e})") from None
    points = [[p.latitude, p.longitude, p.elevation or 0.0]
              for track in gpx.tracks[:1] for segment in track.segments for p in segment.points]
    route_points = [p for r in gpx.routes[:1] for p in r.points]
    if not points:
        points = [[p.latitude, p.longitude, p.elevation or 0.0] for p in route_points]
    turns = tuple((p.latitude, p.longitude, d) for p in route_points
                  if (d := _direction(p.name) or _direction(p.description)) is not None)
    return GeoRoute(_checked(points, path), turns)


def _position(value, path: Path, where: str) -> list[float]:
    """A GeoJSON position ``[lon, lat]`` or ``[lon, lat, alt, ...]`` as [lat, lon, alt]."""
    if (not isinstance(value, list) or len(value) < 2
            or not all(isinstance(c, (int, float)) and not isinstance(c, bool) for c in value)):
        raise ValueError(f"route {path}: {where}: expected a position [longitude, latitude(, altitude)] "
                         f"of numbers, got {json.dumps(value)[:80]}")
    return [float(value[1]), float(value[0]), float(value[2]) if len(value) > 2 else 0.0]


def _positions(value, path: Path, where: str) -> list[list[float]]:
    if not isinstance(value, list):
        raise ValueError(f"route {path}: {where}: expected a list of positions, got {type(value).__name__}")
    return [_position(c, path, f"{where}[{i}]") for i, c in enumerate(value)]


def _geojson(path: Path) -> GeoRoute:
    text = _text(path, "GeoJSON")
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise ValueError(f"route {path}: not JSON ({e})") from None
    if not isinstance(data, dict):
        raise ValueError(f"route {path}: expected a GeoJSON object, got {type(data).__name__}")
    features = data.get("features", [data])
    if not isinstance(features, list):
        raise ValueError(f"route {path}: features: expected a list, got {type(features).__name__}")
    line, turns = None, []
    for i, feature in enumerate(features):
        where = f"features[{i}]" if "features" in data else "the feature"
        if not isinstance(feature, dict):
            raise ValueError(f"route {path}: {where}: expected a Feature object, got {type(feature).__name__}")
        geometry = feature.get("geometry") or {}
        if not isinstance(geometry, dict):
            raise ValueError(f"route {path}: {where}.geometry: expected an object, got {type(geometry).__name__}")
        kind, coordinates = geometry.get("type"), geometry.get("coordinates")
        at = f"{where}.geometry.coordinates"
        if line is None and kind == "LineString":
            line = _positions(coordinates, path, at)
        elif line is None and kind == "MultiLineString":
            if not isinstance(coordinates, list):
                raise ValueError(f"route {path}: {at}: expected a list of lines, got {type(coordinates).__name__}")
            line = [p for k, part in enumerate(coordinates) for p in _positions(part, path, f"{at}[{k}]")]
        elif kind == "Point":
            props = feature.get("properties") or {}
            if not isinstance(props, dict):
                raise ValueError(f"route {path}: {where}.properties: expected an object, got {type(props).__name__}")
            direction = _direction(str(props.get("maneuver", props.get("instruction", ""))))
            if direction is not None:
                lat, lon, _ = _position(coordinates, path, at)
                turns.append((lat, lon, direction))
    if line is None:
        raise ValueError(f"route {path}: no LineString feature")
    return GeoRoute(_checked(line, path), tuple(turns))


def load_route(path: str | Path) -> GeoRoute:
    """The route of a ``.gpx`` or ``.geojson`` / ``.json`` file (``ValueError`` naming the file otherwise)."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"route {path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".gpx":
        return _gpx(path)
    if suffix in (".geojson", ".json"):
        return _geojson(path)
    raise ValueError(f"route {path}: expected a .gpx or .geojson file")


@dataclasses.dataclass(frozen=True)
class Fix:
    """One GNSS fix: position (degrees, metres), UTC time of day (seconds) and, from RMC, course
    over ground (degrees clockwise from true north) and speed (m/s)."""
    lat_deg: float
    lon_deg: float
    alt_m: float
    time_s: float
    course_deg: float | None = None
    speed_mps: float | None = None


def _seconds(t: datetime.time | None) -> float:
    if t is None:
        return math.nan
    return t.hour * 3600 + t.minute * 60 + t.second + t.microsecond / 1e6


def parse_sentence(sentence: str) -> tuple[Fix | None, float | None]:
    """(the fix of a GGA or RMC sentence, the true heading in degrees clockwise from north of an
    HDT sentence: a compass or a dual-antenna receiver), each None where the sentence has none:
    another kind, no fix, an empty heading, or a bad checksum. One parse per sentence."""
    try:
        message = pynmea2.parse(sentence.strip(), check=True)
    except (pynmea2.ParseError, ValueError, AttributeError):
        return None, None
    if isinstance(message, pynmea2.types.talker.GGA):
        if not message.gps_qual or message.latitude is None or not message.lat:
            return None, None
        return Fix(message.latitude, message.longitude, float(message.altitude or 0.0),
                   _seconds(message.timestamp)), None
    if isinstance(message, pynmea2.types.talker.RMC):
        if message.status != "A" or not message.lat:
            return None, None
        course = float(message.true_course) if message.true_course not in (None, "") else None
        speed = float(message.spd_over_grnd) * 0.514444 if message.spd_over_grnd not in (None, "") else None
        return Fix(message.latitude, message.longitude, 0.0, _seconds(message.timestamp), course, speed), None
    if isinstance(message, pynmea2.types.talker.HDT) and message.heading not in (None, ""):
        try:
            return None, float(message.heading)
        except ValueError:
            return None, None
    return None, None


def course_to_yaw(course_deg: float) -> float:
    """ENU yaw (radians CCW from east, wrapped to (-pi, pi]) of a course over ground (degrees CW from north)."""
    yaw = math.pi / 2 - math.radians(course_deg)
    return math.atan2(math.sin(yaw), math.cos(yaw))
