"""Privileged labels against closed forms: pixel classes and depth of hand-built scenes, and the
walkway geometry of routes with a known offset, heading, corner and road side."""
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from urbanvla_jax.sim import walkway
from urbanvla_jax.sim.render import CameraConfig, PixelClass, render_cameras, render_labelled
from urbanvla_jax.sim.world import Semantic

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_render import RES, SIZE, _world  # noqa: E402  (the renderer tests' hand-made worlds)

CAM = CameraConfig(height=32, width=32)
FRONT = 0


def _labelled(world, pose=(0.0, 0.0, 0.0), peds=None, config=CAM):
    if peds is None:
        peds = np.zeros((0, 2))
    peds = np.asarray(peds, np.float32).reshape(-1, 2)
    out = render_labelled(world, np.asarray(pose, np.float32), peds, np.ones(len(peds), bool), config)
    return tuple(np.asarray(x) for x in out)


def _pixel_rays(config=CAM):
    """Per column the horizontal angle (rad, + = left) and per pixel the slope dz per metre."""
    f = config.focal_px
    u = (config.width / 2 - (np.arange(config.width) + 0.5)) / f
    v = (config.height / 2 - (np.arange(config.height) + 0.5)) / f
    return np.arctan(u), v[:, None] / np.sqrt(1.0 + u[None, :] ** 2)


def test_rgb_is_bit_identical_to_render_cameras():
    world = _world(objects=[(6.0, 1.0, 0.3, 2.0, "bin")])
    peds = np.array([[4.0, -1.0]], np.float32)
    images, _, _ = _labelled(world, peds=peds)
    plain = np.asarray(render_cameras(world, np.zeros(3, np.float32), peds, np.ones(1, bool), CAM))
    np.testing.assert_array_equal(images, plain)


def test_ground_pixels_depth_is_height_over_depression():
    """Every ground pixel on a 50 m square of sidewalk: class SIDEWALK, depth h / (-slope) in
    closed form; beyond the raster's edge (over 25 m ahead, with the column's angle) the ground
    counts as sky."""
    _, pixel_class, depth = _labelled(_world())
    angle, slope = _pixel_rays()
    distance = CAM.camera_height_m / np.maximum(-slope, 1e-9)
    forward = distance * np.cos(angle)[None, :]
    on_raster = (slope < 0) & (forward < 24.5)
    off_raster = (slope >= 0) | (forward > 25.5)
    for camera in range(4):
        np.testing.assert_allclose(depth[camera][on_raster], distance[on_raster], rtol=1e-5)
        assert (pixel_class[camera][on_raster] == PixelClass.SIDEWALK).all()
        assert (pixel_class[camera][off_raster] == PixelClass.SKY).all()
        np.testing.assert_array_equal(depth[camera][off_raster], CAM.max_range_m)


def test_ground_classes_follow_the_raster():
    semantic = np.full((SIZE, SIZE), Semantic.SIDEWALK, np.uint8)
    xs = (np.arange(SIZE) + 0.5) * RES - SIZE * RES / 2
    semantic[:, xs > 5.0] = Semantic.ROAD           # road from 5 m ahead on
    semantic[:, (xs > 2.0) & (xs < 3.0)] = Semantic.CROSSWALK
    _, pixel_class, depth = _labelled(_world(semantic))
    cls, d = pixel_class[FRONT], depth[FRONT]
    _, slope = _pixel_rays()
    angle, _ = _pixel_rays()
    ground_x = d * np.cos(angle)[None, :]            # forward distance of the ground point
    ground = slope < 0
    assert (cls[ground & (ground_x > 5.3) & (ground_x < 24.5)] == PixelClass.ROAD).all()
    assert (cls[ground & (ground_x > 2.3) & (ground_x < 2.7)] == PixelClass.CROSSWALK).all()
    assert (cls[ground & (ground_x < 1.7)] == PixelClass.SIDEWALK).all()


def test_wall_at_known_distance():
    """A façade 8 m ahead (x >= 8): columns at angle a see it at horizontal distance 8 / cos(a)."""
    semantic = np.full((SIZE, SIZE), Semantic.SIDEWALK, np.uint8)
    xs = (np.arange(SIZE) + 0.5) * RES - SIZE * RES / 2
    semantic[:, xs > 8.0] = Semantic.BUILDING
    _, pixel_class, depth = _labelled(_world(semantic))
    angle, slope = _pixel_rays()
    cls, d = pixel_class[FRONT], depth[FRONT]
    expected = 8.0 / np.cos(angle)
    horizon_row = CAM.height // 2 - 1                # just above the horizon: the wall, not the ground
    assert (cls[horizon_row] == PixelClass.BUILDING).all()
    np.testing.assert_allclose(d[horizon_row], expected, atol=0.02)
    # Ground rows whose ground point is nearer than the wall stay ground, at h / depression.
    near = (slope < 0) & (CAM.camera_height_m / np.maximum(-slope, 1e-9) < expected[None, :] - 0.1)
    assert (cls[near] == PixelClass.SIDEWALK).all()


def test_pedestrian_cylinder_and_objects():
    """A pedestrian (r 0.3 m, 1.7 m tall) 5 m ahead: a column at angle a enters it at
    5 cos a - sqrt(r² - 25 sin² a); rows whose ray at that distance is above 1.7 m are not the
    pedestrian. A tree 30° to the left is vegetation, a hydrant 30° to the right an object."""
    world = _world(objects=[(3.46, 2.0, 0.3, 6.0, "tree"), (3.46, -2.0, 0.18, 0.8, "hydrant")])
    _, pixel_class, depth = _labelled(world, peds=[[5.0, 0.0]])
    cls, d = pixel_class[FRONT], depth[FRONT]
    centre = CAM.width // 2
    angle, slope = _pixel_rays()
    a = angle[centre]
    entry = 5.0 * math.cos(a) - math.sqrt(0.3 ** 2 - 25.0 * math.sin(a) ** 2)
    rows = np.arange(CAM.height)
    z = CAM.camera_height_m + slope[:, centre] * entry          # ray height at the entry distance
    body = (z > 0.05) & (z < 1.65)
    assert body.sum() >= 4
    assert (cls[body, centre] == PixelClass.PEDESTRIAN).all()
    np.testing.assert_allclose(d[body, centre], entry, rtol=1e-4)
    assert (cls[rows[z > 1.75], centre] == PixelClass.SKY).all()
    tree_column = int(round(CAM.width / 2 - 0.5 - CAM.focal_px * math.tan(math.pi / 6)))
    assert PixelClass.VEGETATION in cls[:, tree_column]
    hydrant_column = int(round(CAM.width / 2 - 0.5 + CAM.focal_px * math.tan(math.pi / 6)))
    assert (cls[CAM.height // 2 + 1:, hydrant_column] == PixelClass.OBJECT).any()


def test_rear_camera_sees_behind():
    _, pixel_class, depth = _labelled(_world(), peds=[[-3.0, 0.0]])
    rear = 3
    assert (pixel_class[rear, CAM.height // 2, CAM.width // 2 - 1: CAM.width // 2 + 1] == PixelClass.PEDESTRIAN).all()
    np.testing.assert_allclose(depth[rear, CAM.height // 2, CAM.width // 2], 2.7, atol=0.05)


# ----------------------------------------------------------------------------- walkway geometry


def _route(points):
    return walkway.ReferenceRoute.create(np.asarray(points, np.float64))


def test_walkway_offset_and_heading_on_a_straight_route():
    """Route along +x at y = 0; robot at (10, -1.5) yawed 0.2 rad left: the route's closest point
    (10, 0) and the point 4 m ahead (14, 0) in the robot's frame, in closed form."""
    route = _route([(0.0, 0.0), (50.0, 0.0)])
    yaw = 0.2
    labels = walkway.walkway_geometry(_world(), route, np.array([[10.0, -1.5, yaw]]))[0]
    c, s = math.cos(yaw), math.sin(yaw)
    np.testing.assert_allclose(labels[0], 1.5 * c, atol=1e-5)
    np.testing.assert_allclose(labels[1], -yaw, atol=1e-6)
    np.testing.assert_allclose(labels[2], -s * 4.0 + c * 1.5, atol=1e-5)
    np.testing.assert_allclose(labels[3], -yaw, atol=1e-6)
    assert labels[4] == walkway.WalkwayConfig().corner_cap_m          # no corner ahead
    assert labels[5] == 0.0                                          # no road anywhere


def test_walkway_corner_distance_and_heading_ahead():
    """An L route (0,0) -> (30,0) -> (30,30): at (20, 0) the corner is 10 m on; at (28, 0) the
    point 4 m ahead is (30, 2), heading +pi/2."""
    route = _route([(0.0, 0.0), (30.0, 0.0), (30.0, 30.0)])
    labels = walkway.walkway_geometry(_world(), route, np.array([[20.0, 0.0, 0.0], [28.0, 0.0, 0.0]]))
    np.testing.assert_allclose(labels[0, 4], 10.0, atol=1.01)       # corners on a 1 m resampling
    np.testing.assert_allclose(labels[1, 2], 2.0, atol=1e-5)
    np.testing.assert_allclose(labels[1, 3], math.pi / 2, atol=1e-6)
    np.testing.assert_allclose(labels[1, 0], 0.0, atol=1e-6)


def test_heading_turns_smoothly_through_a_corner():
    """At the vertex of a right-angle corner the route's direction is the chord's: pi/4 with a
    2 m window ((28, 0) -> (30, 2)); 2 m or more from the vertex it is the leg's own."""
    route = _route([(0.0, 0.0), (30.0, 0.0), (30.0, 30.0)])
    np.testing.assert_allclose(walkway.heading_at(route, [27.0, 30.0, 33.0], 2.0), [0.0, math.pi / 4, math.pi / 2],
                               atol=1e-9)


@pytest.mark.parametrize("road_y, side", [(-4.0, -1.0), (4.0, 1.0)])
def test_road_side(road_y, side):
    semantic = np.full((SIZE, SIZE), Semantic.SIDEWALK, np.uint8)
    ys = (np.arange(SIZE) + 0.5) * RES - SIZE * RES / 2
    semantic[(ys < road_y) if road_y < 0 else (ys > road_y)] = Semantic.ROAD
    route = _route([(-20.0, 0.0), (20.0, 0.0)])
    labels = walkway.walkway_geometry(_world(semantic), route, np.array([[0.0, 1.0, 3.0]]))[0]
    assert labels[5] == side


def test_walkway_rejects_bad_poses():
    route = _route([(0.0, 0.0), (10.0, 0.0)])
    with pytest.raises(ValueError, match="poses"):
        walkway.walkway_geometry(_world(), route, np.array([[0.0, np.nan, 0.0]]))
