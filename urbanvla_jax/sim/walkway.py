"""Where the walkway is, relative to the robot: per-frame privileged labels of the reference route.

The reference route is the simulator's accurate route along the sidewalk (planned with a
centreline bias, so it runs along the middle of the walkway). For a robot pose the labels are,
in the robot's egocentric frame (x forward, y left):

* ``lateral_m``: the signed lateral offset of the route's closest point (m, + = the route is to
  the robot's left);
* ``heading_rad``: the route's direction there relative to the robot's yaw (rad, + = the route
  points to the left of where the robot faces); the direction is that of the chord between the
  route points ``heading_window_m`` before and after, so that it turns smoothly through a corner
  instead of jumping at its vertex;
* ``lateral_ahead_m`` / ``heading_ahead_rad``: the same for the route point ``ahead_m`` further
  along the route;
* ``corner_m``: the distance along the route to its next corner (``route.corners``), capped at
  ``corner_cap_m``;
* ``road_side``: +1 when the nearest road (or lane marking) across the route is on its left,
  -1 on its right, 0 when there is none within ``road_search_m`` on either side.

Numpy, outside jit: the frame sampler (``data.perception``) computes them once per frame.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.route import corners as corners_lib
from urbanvla_jax.sim.world import Semantic, World, semantic_at_points

GEOMETRY_FIELDS = ("lateral_m", "heading_rad", "lateral_ahead_m", "heading_ahead_rad", "corner_m", "road_side")
NUM_GEOMETRY = len(GEOMETRY_FIELDS)


@dataclasses.dataclass(frozen=True)
class WalkwayConfig:
    """How far ahead the second route point lies, the corner-distance cap and the road search (m)."""

    ahead_m: float = 4.0
    heading_window_m: float = 2.0
    corner_cap_m: float = 30.0
    road_search_m: float = 15.0
    road_search_step_m: float = 0.25

    def __post_init__(self):
        for name in ("ahead_m", "heading_window_m", "corner_cap_m", "road_search_m", "road_search_step_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"WalkwayConfig.{name}: expected a positive finite number, got {value!r}")


@dataclasses.dataclass(frozen=True)
class ReferenceRoute:
    """A reference route prepared for labelling: points (M, 2) world m, arc (M,) m, corner arcs (K,) m."""

    xy: np.ndarray
    arc: np.ndarray
    corner_arc: np.ndarray

    @classmethod
    def create(cls, route_xy) -> ReferenceRoute:
        xy = geometry.check_polyline(route_xy, "reference_route")
        arc = geometry.arc_length(xy)
        corners = corners_lib.route_corners(xy, arc, corners_lib.CornerConfig())
        return cls(xy, arc, np.asarray(corners.arc_m, np.float64))

    @property
    def length_m(self) -> float:
        return float(self.arc[-1])


def heading_at(route: ReferenceRoute, s, window_m: float) -> np.ndarray:
    """Direction (rad) of the route at arc positions ``s`` (...,): of the chord from ``s - window_m``
    to ``s + window_m`` (clipped to the route)."""
    s = np.asarray(s, np.float64)
    a = geometry.interpolate(route.xy, np.clip(s - window_m, 0.0, route.length_m), route.arc)
    b = geometry.interpolate(route.xy, np.clip(s + window_m, 0.0, route.length_m), route.arc)
    d = b - a
    return np.arctan2(d[..., 1], d[..., 0])


def road_side(world: World, xy, direction, config: WalkwayConfig = WalkwayConfig()) -> np.ndarray:
    """+1 / -1 / 0 (...,): the nearest road cell across ``direction`` (rad) from points ``xy``
    (..., 2) world m lies left / right / nowhere within ``config.road_search_m``."""
    xy = np.asarray(xy, np.float64)
    direction = np.asarray(direction, np.float64)
    normal = np.stack([-np.sin(direction), np.cos(direction)], -1)              # left of the route
    steps = np.arange(config.road_search_step_m, config.road_search_m + 1e-9, config.road_search_step_m)

    def first_road(sign: float) -> np.ndarray:
        cls, inside = semantic_at_points(world, xy[..., None, :] + sign * steps[:, None] * normal[..., None, :])
        road = inside & ((cls == Semantic.ROAD) | (cls == Semantic.LANE_MARKING))
        return np.where(road.any(-1), steps[np.argmax(road, -1)], np.inf)

    left, right = first_road(1.0), first_road(-1.0)
    return np.where(np.isfinite(np.minimum(left, right)), np.where(left <= right, 1.0, -1.0), 0.0)


def walkway_geometry(world: World, route: ReferenceRoute, poses,
                     config: WalkwayConfig = WalkwayConfig()) -> np.ndarray:
    """The ``GEOMETRY_FIELDS`` labels of robot poses: (N, 3) (or one (3,)) world [x, y, yaw] -> (N, 6) float32."""
    poses = np.atleast_2d(np.asarray(poses, np.float64))
    if poses.ndim != 2 or poses.shape[1] != 3 or not np.isfinite(poses).all():
        raise ValueError(f"poses: expected finite (N, 3) [x, y, yaw], got shape {np.shape(poses)}")
    here = geometry.project(route.xy, poses[:, :2], route.arc)
    s_here = here.arc_m
    s_ahead = np.minimum(s_here + config.ahead_m, route.length_m)
    ahead_xy = geometry.interpolate(route.xy, s_ahead, route.arc)
    yaw = poses[:, 2]
    c, s = np.cos(yaw), np.sin(yaw)

    def lateral(points):
        d = points - poses[:, :2]
        return -s * d[:, 0] + c * d[:, 1]

    heading_here = heading_at(route, s_here, config.heading_window_m)
    upcoming = route.corner_arc[None, :] > s_here[:, None] + 1e-6
    corner = np.where(upcoming, route.corner_arc[None, :] - s_here[:, None], np.inf).min(-1, initial=np.inf)
    labels = np.stack([
        lateral(here.closest),
        geometry.wrap_angle(heading_here - yaw),
        lateral(ahead_xy),
        geometry.wrap_angle(heading_at(route, s_ahead, config.heading_window_m) - yaw),
        np.minimum(corner, config.corner_cap_m),
        road_side(world, here.closest, heading_here, config),
    ], -1)
    return labels.astype(np.float32)
