"""Renderer geometry: bearings, occlusion, ground classes, façades, batching."""
import math

import jax
import numpy as np
import pytest

from urbanvla_jax.sim import world as W
from urbanvla_jax.sim.render import CameraConfig, render_cameras
from urbanvla_jax.sim.world import OBJECT_CATEGORIES, SEMANTIC_RGB, Semantic

CAM = CameraConfig(height=32, width=32)
RES = 0.25
SIZE = 200                      # 50 m x 50 m raster centred on the origin
FRONT, LEFT, RIGHT, REAR = range(4)


def _world(semantic=None, objects=(), facade=(150, 60, 40)):
    """Hand-made World centred on (0, 0); objects: (x, y, radius, height, category)."""
    if semantic is None:
        semantic = np.full((SIZE, SIZE), Semantic.SIDEWALK, np.uint8)
    k = max(4, len(objects))
    xy = np.zeros((k, 2), np.float32)
    size = np.zeros((k, 2), np.float32)
    height = np.zeros(k, np.float32)
    category = np.zeros(k, np.int32)
    valid = np.zeros(k, bool)
    for n, (x, y, r, h, cat) in enumerate(objects):
        xy[n], size[n], height[n] = (x, y), (r, r), h
        category[n], valid[n] = OBJECT_CATEGORIES.index(cat), True
    facade_color = np.zeros((SIZE, SIZE, 3), np.uint8)
    facade_color[semantic == Semantic.BUILDING] = facade
    return W.World(
        semantic=semantic, zone=np.zeros((SIZE, SIZE), np.uint8), facade_color=facade_color,
        origin=np.array([-SIZE * RES / 2] * 2, np.float32), resolution=np.array(RES, np.float32),
        object_xy=xy, object_size=size, object_height=height,
        object_shape=np.zeros(k, np.int32), object_category=category, object_valid=valid)


def _render(world, pose=(0.0, 0.0, 0.0), peds=None, config=CAM):
    if peds is None:
        peds = np.zeros((0, 2))
    peds = np.asarray(peds, np.float32).reshape(-1, 2)
    return np.asarray(render_cameras(world, np.asarray(pose, np.float32), peds,
                                     np.ones(len(peds), bool), config))


def _expected_column(bearing, config=CAM):
    """Pixel column (float) of a horizontal bearing (rad, + = left) in a pinhole image."""
    f = (config.width / 2) / math.tan(math.radians(config.hfov_deg) / 2)
    return config.width / 2 - 0.5 - f * math.tan(bearing)


def _changed_columns(a, b):
    return np.nonzero(np.any(a != b, axis=(0, 2)))[0]


@pytest.mark.parametrize("bearing_deg", [30.0, -30.0, 0.0, 15.0])
def test_object_bearing_maps_to_pixel_column(bearing_deg):
    bearing = math.radians(bearing_deg)
    d = 6.0
    obj = (d * math.cos(bearing), d * math.sin(bearing), 0.2, 3.0, "pole")
    empty = _render(_world())
    with_obj = _render(_world(objects=[obj]))
    cols = _changed_columns(empty[FRONT], with_obj[FRONT])
    assert len(cols) > 0
    assert abs(cols.mean() - _expected_column(bearing)) <= 1.0
    if bearing_deg > 0:    # an object to the left appears in the left half
        assert cols.max() < CAM.width / 2
    if bearing_deg < 0:
        assert cols.min() >= CAM.width / 2
    # The other cameras only see it if it is inside their field of view.
    assert np.array_equal(empty[REAR], with_obj[REAR])


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_side_and_rear_cameras_look_where_their_azimuth_points(yaw):
    for camera, azimuth in zip(range(4), CAM.azimuths):
        direction = yaw + azimuth
        obj = (5.0 * math.cos(direction), 5.0 * math.sin(direction), 0.3, 2.0, "bin")
        a = _render(_world(), pose=(0.0, 0.0, yaw))
        b = _render(_world(objects=[obj]), pose=(0.0, 0.0, yaw))
        cols = _changed_columns(a[camera], b[camera])
        assert abs(cols.mean() - _expected_column(0.0)) <= 1.0, camera
        others = [c for c in range(4) if c != camera]
        assert all(np.array_equal(a[c], b[c]) for c in others)


def test_near_object_occludes_far_one():
    near = (4.0, 0.0, 0.3, 2.5, "hydrant")
    far = (8.0, 0.0, 0.6, 3.0, "bin")
    both = _render(_world(objects=[near, far]))[FRONT]
    near_only = _render(_world(objects=[near]))[FRONT]
    far_only = _render(_world(objects=[far]))[FRONT]
    empty = _render(_world())[FRONT]
    near_px = np.any(near_only != empty, axis=-1)
    far_px = np.any(far_only != empty, axis=-1)
    overlap = near_px & far_px
    assert overlap.sum() > 10
    np.testing.assert_array_equal(both[overlap], near_only[overlap])
    # Where only the far object is, it is still visible.
    np.testing.assert_array_equal(both[far_px & ~near_px], far_only[far_px & ~near_px])


def test_pedestrian_is_drawn_and_occludes():
    empty = _render(_world())[FRONT]
    with_ped = _render(_world(), peds=[[5.0, 0.0]])[FRONT]
    cols = _changed_columns(empty[None], with_ped[None])
    assert abs(cols.mean() - _expected_column(0.0)) <= 1.0
    # 1.7 m tall at 5 m seen from 1.2 m: top edge at elevation atan(0.5 / 5).
    f = (CAM.width / 2) / math.tan(math.radians(CAM.hfov_deg) / 2)
    top_row = CAM.height / 2 - f * 0.5 / 5.0
    rows = np.nonzero(np.any(empty != with_ped, axis=(1, 2)))[0]
    assert abs(rows.min() - top_row) <= 1.0


def _nearest_class(rgb):
    return int(np.argmin(np.abs(SEMANTIC_RGB.astype(int) - rgb.astype(int)).sum(-1)))


def test_ground_classes_have_their_colours_at_known_pixels():
    # Grass to the left (y > 0), road to the right, crosswalk band 2-3 m ahead.
    semantic = np.full((SIZE, SIZE), Semantic.ROAD, np.uint8)
    ys = (np.arange(SIZE) + 0.5) * RES - SIZE * RES / 2
    xs = ys
    semantic[ys > 0, :] = Semantic.GRASS
    band = (xs > 1.6) & (xs < 3.0)
    semantic[:, band] = Semantic.CROSSWALK
    img = _render(_world(semantic))[FRONT]
    f = (CAM.width / 2) / math.tan(math.radians(CAM.hfov_deg) / 2)

    def ground_pixel(x, y):
        """Pixel (row, col) of the ground point (x, y) in the front camera at the origin."""
        col = CAM.width / 2 - f * y / x
        row = CAM.height / 2 + f * CAM.camera_height_m / x
        return int(row), int(col)

    assert _nearest_class(img[ground_pixel(6.0, 2.0)]) == Semantic.GRASS
    assert _nearest_class(img[ground_pixel(6.0, -2.0)]) == Semantic.ROAD
    assert _nearest_class(img[ground_pixel(2.3, 0.05)]) == Semantic.CROSSWALK
    sky = img[0, CAM.width // 2].astype(int)
    assert sky[2] > sky[0] + 30   # blue sky above the horizon


def test_facade_meets_ground_at_the_wall_distance():
    semantic = np.full((SIZE, SIZE), Semantic.SIDEWALK, np.uint8)
    xs = (np.arange(SIZE) + 0.5) * RES - SIZE * RES / 2
    semantic[:, xs >= 10.0] = Semantic.BUILDING
    img = _render(_world(semantic, facade=(40, 200, 40)), config=CameraConfig(64, 64))[FRONT]
    f = 32 / math.tan(math.radians(45.0))
    col = 32
    u = (32 - (col + 0.5)) / f
    # Wall base: slope -h / 10 along this column's ray (horizontal range 10 / cos(atan(u))).
    base = 32 - 0.5 + f * math.sqrt(1 + u * u) * 1.2 / (10.0 * math.sqrt(1 + u * u))
    above, below = img[int(base) - 1, col].astype(int), img[int(base) + 2, col].astype(int)
    assert above[1] > above[0] + 40 and above[1] > above[2] + 40        # green façade
    assert abs(below[0] - below[1]) < 20                                 # grey sidewalk


def test_batched_render_equals_per_item_renders():
    world_a, info_a = W.generate_world(1, "train", W.WorldConfig(raster_shape=(384, 384),
                                                               max_objects=160))
    world_b, info_b = W.generate_world(2, "test", W.WorldConfig(raster_shape=(384, 384),
                                                              max_objects=160))
    pose_a = W.sample_task(world_a, info_a, 0)[0]
    pose_b = W.sample_task(world_b, info_b, 1)[0]
    peds = np.array([[[pose_a[0] + 3, pose_a[1]]], [[pose_b[0], pose_b[1] + 2]]], np.float32)
    valid = np.ones((2, 1), bool)
    worlds = jax.tree.map(lambda *x: np.stack(x), world_a, world_b)
    batched = jax.jit(jax.vmap(lambda w, p, x, v: render_cameras(w, p, x, v, CAM)))(
        worlds, np.stack([pose_a, pose_b]), peds, valid)
    single_a = render_cameras(world_a, pose_a, peds[0], valid[0], CAM)
    single_b = render_cameras(world_b, pose_b, peds[1], valid[1], CAM)
    np.testing.assert_array_equal(np.asarray(batched[0]), np.asarray(single_a))
    np.testing.assert_array_equal(np.asarray(batched[1]), np.asarray(single_b))
    assert batched.shape == (2, 4, 32, 32, 3) and batched.dtype == np.uint8
    assert np.asarray(single_a).std() > 10      # a real scene, not a flat colour


def test_bad_inputs_are_rejected():
    world = _world()
    with pytest.raises(ValueError, match="pose"):
        render_cameras(world, np.zeros(4, np.float32), np.zeros((0, 2)), np.zeros(0, bool), CAM)
    with pytest.raises(ValueError, match="ped_xy"):
        render_cameras(world, np.zeros(3, np.float32), np.zeros((2, 3)), np.zeros(2, bool), CAM)
    with pytest.raises(ValueError, match="hfov_deg"):
        CameraConfig(hfov_deg=190.0)


def test_birdseye_and_episode_video_round_trip(tmp_path):
    import cv2

    from urbanvla_jax import viz

    semantic = np.full((SIZE, SIZE), Semantic.ROAD, np.uint8)
    semantic[:, SIZE // 2:] = Semantic.SIDEWALK
    world = _world(semantic, objects=[(5.0, 5.0, 0.3, 1.0, "bin")])
    route = np.array([[-10.0, 0.0], [10.0, 0.0]], np.float32)
    bird = viz.birdseye(world, reference_route=route, agent_pose=(0.0, -10.0, 0.0), size_px=100)
    assert bird.shape == (100, 100, 3) and bird.dtype == np.uint8
    # North up, x to the right: road (x < 0) in the left half, sidewalk in the right half.
    road, walk = SEMANTIC_RGB[Semantic.ROAD], SEMANTIC_RGB[Semantic.SIDEWALK]
    np.testing.assert_array_equal(bird[10, 10], road)
    np.testing.assert_array_equal(bird[10, 90], walk)
    assert tuple(bird[50, 30]) == viz.REFERENCE_RGB          # route along y = 0
    assert tuple(bird[70, 49]) == viz.AGENT_RGB              # agent at y = -10 (south)
    frames = [_render(world, pose=(0.0, float(k), 0.0)) for k in range(3)]
    path = viz.write_episode_video(str(tmp_path / "episode.mp4"), frames, [bird] * 3, fps=2)
    video = cv2.VideoCapture(path)
    count, shape = 0, None
    while True:
        ok, frame = video.read()
        if not ok:
            break
        count, shape = count + 1, frame.shape
    assert count == 3
    expected = viz.compose_frame(frames[0], bird).shape
    assert shape == expected
    with pytest.raises(ValueError, match="equal length"):
        viz.write_episode_video(str(tmp_path / "bad.mp4"), frames, [bird], fps=2)
