"""Geometry: frames, poses and polylines against hand-computed values."""
import numpy as np
import pytest

from urbanvla_jax import geometry as g

S = np.sqrt(0.5)


def test_wrap_angle_half_open_interval():
    got = g.wrap_angle([0.0, np.pi, -np.pi, 3 * np.pi, -1.5 * np.pi, 2 * np.pi + 0.1, -0.1])
    np.testing.assert_allclose(got, [0.0, np.pi, np.pi, np.pi, 0.5 * np.pi, 0.1, -0.1], atol=1e-12)


@pytest.mark.parametrize(
    "yaw, world_point, ego_point",
    [
        (0.0, (3.0, 2.0), (2.0, 0.0)),              # 2 m ahead
        (0.0, (1.0, 5.0), (0.0, 3.0)),              # 3 m to the left
        (np.pi / 2, (1.0, 3.0), (1.0, 0.0)),        # facing north, point north
        (np.pi / 2, (0.0, 2.0), (0.0, 1.0)),        # facing north, west is left
        (np.pi, (0.0, 2.0), (1.0, 0.0)),            # facing west
        (-np.pi / 2, (2.0, 2.0), (0.0, 1.0)),       # facing south, east is left
        (np.pi / 4, (1.0 + S, 2.0 + S), (1.0, 0.0)),
        (np.pi / 4, (1.0 - S, 2.0 + S), (0.0, 1.0)),
    ],
)
def test_world_to_ego_known_points(yaw, world_point, ego_point):
    pose = np.array([1.0, 2.0, yaw])
    got = g.world_to_ego_points(np.array([world_point]), pose)
    np.testing.assert_allclose(got, [ego_point], atol=1e-12)
    np.testing.assert_allclose(g.ego_to_world_points(got, pose), [world_point], atol=1e-12)


def test_points_round_trip_batched():
    rng = np.random.default_rng(0)
    poses = np.concatenate([rng.normal(size=(4, 2)) * 50, rng.uniform(-np.pi, np.pi, (4, 1))], 1)
    points = rng.normal(size=(4, 7, 2)) * 20
    ego = g.world_to_ego_points(points, poses)
    assert ego.shape == (4, 7, 2)
    np.testing.assert_allclose(g.ego_to_world_points(ego, poses), points, atol=1e-9)
    # Distances are preserved by a rigid transform.
    np.testing.assert_allclose(
        np.linalg.norm(ego, axis=-1), np.linalg.norm(points - poses[:, None, :2], axis=-1), atol=1e-9
    )


def test_compose_invert_and_relative_poses():
    a = np.array([1.0, 0.0, np.pi / 2])
    b = np.array([1.0, 0.0, 0.0])
    # One metre forward from a pose at (1, 0) facing north lands at (1, 1).
    np.testing.assert_allclose(g.compose(a, b), [1.0, 1.0, np.pi / 2], atol=1e-12)
    np.testing.assert_allclose(g.compose(g.invert(a), a), [0.0, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(g.invert([2.0, 0.0, np.pi]), [2.0, 0.0, np.pi], atol=1e-12)
    world = np.array([[1.0, 1.0, np.pi], [3.0, 0.0, -np.pi / 2]])
    ego = g.world_to_ego_poses(world, a)
    # (1, 1) is 1 m ahead of a; facing west is +90 deg from north.
    # (3, 0) is 2 m to the right; facing south is pi from north.
    np.testing.assert_allclose(ego, [[1.0, 0.0, np.pi / 2], [0.0, -2.0, np.pi]], atol=1e-12)
    np.testing.assert_allclose(g.ego_to_world_poses(ego, a), world, atol=1e-12)


def test_arc_length_and_heading():
    xy = np.array([[0.0, 0.0], [3.0, 4.0], [3.0, 10.0]])
    np.testing.assert_allclose(g.arc_length(xy), [0.0, 5.0, 11.0])
    np.testing.assert_allclose(
        g.heading(np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])), [0.0, np.pi / 4, np.pi / 2]
    )


def test_project_arc_and_signed_lateral():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    points = np.array([[5.0, 2.0], [5.0, -3.0], [12.0, 5.0], [-3.0, 4.0], [11.0, 11.0]])
    p = g.project(xy, points)
    np.testing.assert_allclose(p.arc_m, [5.0, 5.0, 15.0, 0.0, 20.0])
    # (11, 11) lies past the end of a northbound segment, to its east: right, negative.
    np.testing.assert_allclose(p.lateral_m, [2.0, -3.0, -2.0, 5.0, -np.sqrt(2.0)])
    np.testing.assert_allclose(p.closest, [[5, 0], [5, 0], [10, 5], [0, 0], [10, 10]])
    np.testing.assert_array_equal(p.segment, [0, 0, 1, 0, 1])
    one = g.project(xy, np.array([12.0, 5.0]))
    assert one.arc_m.shape == () and float(one.arc_m) == 15.0


def test_resample_and_interpolate():
    xy = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    want = [[0, 0], [3, 0], [6, 0], [9, 0], [10, 2], [10, 5], [10, 8], [10, 10]]
    np.testing.assert_allclose(g.resample(xy, 3.0), want, atol=1e-12)
    np.testing.assert_allclose(g.resample(xy, 3.0, include_end=False), want[:-1], atol=1e-12)
    np.testing.assert_allclose(g.resample(xy, 5.0), [[0, 0], [5, 0], [10, 0], [10, 5], [10, 10]])
    np.testing.assert_allclose(g.interpolate(xy, [-1.0, 12.5, 99.0]), [[0, 0], [10, 2.5], [10, 10]])
    with pytest.raises(ValueError, match="step_m"):
        g.resample(xy, 0.0)


def test_self_intersects():
    assert g.self_intersects(np.array([[0, 0], [10, 10], [10, 0], [0, 10.0]]))
    # East 30, north 10, west 10, south 20: the last leg crosses the first.
    assert g.self_intersects(np.array([[0, 0], [30, 0], [30, 10], [20, 10], [20, -10.0]]))
    assert not g.self_intersects(np.array([[0, 0], [30, 0], [30, 10], [20, 10], [20, 5.0]]))
    assert not g.self_intersects(np.array([[0, 0], [10, 0], [10, -40.0]]))
    # Through a vertex of an axis-aligned path, and back to the start.
    assert g.self_intersects(np.array([[0, 0], [20, 0], [30, 0], [30, 10], [20, 10], [20, 0], [20, -5.]]))
    assert g.self_intersects(np.array([[0, 0], [1, 0], [1, 1], [0, 1], [0, 0.0]]))
    straight = np.stack([np.arange(50.0), np.zeros(50)], 1)
    assert not g.self_intersects(straight)
    t = np.linspace(0, 4 * np.pi, 400)
    assert not g.self_intersects(np.stack([t * np.cos(t), t * np.sin(t)], 1))  # a spiral


def test_check_polyline_drops_duplicates_and_rejects_bad_input():
    xy = g.check_polyline([[0, 0], [0, 0], [1, 0], [1, 0], [2, 0]], "route_xy")
    np.testing.assert_array_equal(xy, [[0, 0], [1, 0], [2, 0]])
    bad = {
        "empty": np.zeros((0, 2)),
        "shape": np.zeros((3, 3)),
        "single": [[1.0, 2.0]],
        "all duplicates": [[1.0, 2.0], [1.0, 2.0]],
        "nan": [[0, 0], [np.nan, 1.0]],
        "inf": [[0, 0], [1.0, np.inf]],
    }
    for _case, value in bad.items():
        with pytest.raises(ValueError, match="route_xy"):
            g.check_polyline(value, "route_xy")
    with pytest.raises(ValueError, match="pose"):
        g.check_pose([0.0, 0.0, np.nan])
    with pytest.raises(ValueError, match="pose"):
        g.check_pose([0.0, 0.0])
