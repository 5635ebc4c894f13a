"""Env dynamics, contacts, termination, bad actions, app-route noise and determinism."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from urbanvla_jax import geometry
from urbanvla_jax.sim import env, render
from urbanvla_jax.sim import world as world_lib

S = world_lib.Semantic
RES = 0.25


def hand_world(objects=(), size=(160, 320), building_rows=None, road_cols=None):
    """A flat sidewalk world, 80 m (x) by 40 m (y); objects: (x, y, size_x, size_y, shape)."""
    h, w = size
    semantic = np.full((h, w), S.SIDEWALK, np.uint8)
    if building_rows is not None:
        semantic[building_rows[0]:building_rows[1]] = S.BUILDING
    if road_cols is not None:
        semantic[:, road_cols[0]:road_cols[1]] = S.ROAD
    k = 8
    xy = np.zeros((k, 2), np.float32)
    half = np.zeros((k, 2), np.float32)
    shape = np.zeros(k, np.int32)
    valid = np.zeros(k, bool)
    for n, (x, y, sx, sy, sh) in enumerate(objects):
        xy[n], half[n], shape[n], valid[n] = (x, y), (sx, sy), sh, True
    return world_lib.World(
        semantic=semantic, zone=np.full((h, w), 2, np.uint8), facade_color=np.zeros((h, w, 3), np.uint8),
        origin=np.zeros(2, np.float32), resolution=np.float32(RES), object_xy=xy, object_size=half,
        object_height=np.ones(k, np.float32), object_shape=shape, object_category=np.zeros(k, np.int32),
        object_valid=valid)


CONFIG = env.EnvConfig(task="pointnav", render=False, camera=render.CameraConfig(height=8, width=8))
# A timed trajectory asking for 3 m per decision straight ahead (the robot is capped at 1.5 m).
STRAIGHT = np.stack([3.0 * np.arange(1, 9), np.zeros(8), np.zeros(8)], -1).astype(np.float32)


def episode(world, start=(5.0, 20.0, 0.0), goal=(75.0, 20.0), config=CONFIG, seed=0):
    route = np.stack([np.linspace(start[0], goal[0], 50), np.linspace(start[1], goal[1], 50)], -1)
    return jax.device_put(env.make_task_params(config, world, np.array(start), np.array(goal), route, seed))


step = jax.jit(env.step)
reset = jax.jit(env.reset)


def test_straight_trajectory_moves_at_most_1_5_m_per_decision():
    params = episode(hand_world())
    state, _ = reset(params, jax.random.key(0))
    state, _, rewards, done, info = step(params, state, STRAIGHT)
    np.testing.assert_allclose(state.pose, [6.5, 20.0, 0.0], atol=1e-4)     # capped at 1.5 m
    assert float(state.driven_m) == pytest.approx(1.5, abs=1e-4)
    # Route completion increment = 1.5 m / 70 m.
    assert float(rewards["completion"]) == pytest.approx(1.5 / 70.0, abs=1e-3)
    short = STRAIGHT * np.array([1.0 / 3.0, 1.0, 1.0], np.float32)           # a 1 m path
    state, *_ = step(params, state, short)
    np.testing.assert_allclose(state.pose[:2], [7.5, 20.0], atol=1e-4)
    assert not bool(done) and not bool(info["invalid_action"])


def test_turning_trajectory_follows_the_arc():
    params = episode(hand_world())
    state, _ = reset(params, jax.random.key(0))
    # Waypoint 1 is 1.5 m along the circle of radius 2 m tangent to the heading: the agent drives
    # that arc and ends on it, facing along it (0.75 rad); later waypoints do not change the motion.
    theta = 0.75 * np.arange(1, 9)
    arc = np.stack([2 * np.sin(theta), 2 * (1 - np.cos(theta)), theta], -1).astype(np.float32)
    for later in (arc[1:], np.zeros((7, 3), np.float32)):
        moved, *_ = step(params, state, np.concatenate([arc[:1], later]))
        np.testing.assert_allclose(moved.pose, [5.0 + 2 * np.sin(0.75), 20.0 + 2 * (1 - np.cos(0.75)), 0.75],
                                   atol=1e-4)
        assert float(moved.driven_m) == pytest.approx(1.5, abs=2e-3)   # along the arc (5 chords of it)


@pytest.mark.parametrize("first, pose", [
    ((0.0, 0.0, 0.0), (5.0, 20.0, 0.0)),          # a trajectory that stops: the robot stands
    ((0.5, 0.0, 0.0), (5.5, 20.0, 0.0)),          # slowing: half a metre in the decision
    ((-0.5, 0.0, 0.0), (4.5, 20.0, 0.0)),         # waypoint 1 behind: it backs up, facing ahead
    ((0.0, 0.0, 0.6), (5.0, 20.0, 0.6)),          # within 5 cm: it turns in place to the yaw
])
def test_the_tracking_controller_drives_to_waypoint_one(first, pose):
    params = episode(hand_world())
    state, _ = reset(params, jax.random.key(0))
    trajectory = np.tile(np.asarray(first, np.float32), (8, 1))
    trajectory[1:, 0] += 1.5 * np.arange(1, 8)      # where it is to be later does not move it now
    for _ in range(3 if first == (0.0, 0.0, 0.0) else 1):
        state, *_ = step(params, state, trajectory)
    np.testing.assert_allclose(state.pose, pose, atol=1e-4)


def test_a_waypoint_just_beside_the_robot_is_no_u_turn():
    # Waypoint 1 6 cm to the left asks for a half circle of 3 cm radius; the controller drives at
    # most the expert's sharpest arc (curvature 1.2 / m) towards it instead: a few cm, a small turn.
    poses = np.asarray(env.track_motion(jnp.asarray([[0.001, 0.06, 0.0]]), 1.5, 5))
    assert abs(poses[-1, 2]) < 0.1 and np.hypot(*poses[-1, :2]) < 0.1
    # The expert's sharpest arc itself is driven exactly.
    sharp = np.asarray(env.timed_arc(1.2, 1.5, 8))
    np.testing.assert_allclose(np.asarray(env.track_motion(jnp.asarray(sharp), 1.5, 5))[-1], sharp[0], atol=1e-5)


def test_a_timed_arc_drives_its_arc_then_goes_straight():
    arc = np.asarray(env.timed_arc(0.5, 1.2, 4))
    theta = 0.6
    first = [np.sin(theta) / 0.5, (1 - np.cos(theta)) / 0.5, theta]
    np.testing.assert_allclose(arc[0], first, atol=1e-6)
    np.testing.assert_allclose(arc[3, :2], np.array(first[:2]) + 3 * 1.2 * np.array([np.cos(theta), np.sin(theta)]),
                               atol=1e-5)
    np.testing.assert_allclose(arc[:, 2], theta, atol=1e-6)
    backing = np.asarray(env.timed_arc(0.0, -0.6, 3))
    np.testing.assert_allclose(backing, np.tile([-0.6, 0.0, 0.0], (3, 1)), atol=1e-4)   # backs up, then stands


def test_contacts_with_hand_placed_object_building_and_road():
    # Cylinder r = 0.3 at 1.8 m ahead: after 1.5 m the footprint front is at 5 + 1.5 + 0.75 = 7.25
    # > 6.8 - 0.3 -> object contact. Box 0.2 x 0.2 m half extents at (5, 21.0): the footprint's left
    # edge is at 20.5 < 21.0 - 0.2? no -> clear; at (5, 20.6) it overlaps.
    world = hand_world(objects=[(6.8, 20.0, 0.3, 0.3, 0), (5.0, 21.0, 0.2, 0.2, 1)])
    params = episode(world)
    state, _ = reset(params, jax.random.key(0))
    state, _, rewards, _, info = step(params, state, STRAIGHT)
    np.testing.assert_array_equal(info["contacts"], [True, False, False, False])
    assert float(rewards["collision"]) == 1.0 and float(rewards["deviation"]) == 0.0
    boxed = episode(hand_world(objects=[(5.0, 20.6, 0.2, 0.2, 1)]))
    state, _ = reset(boxed, jax.random.key(0))
    _, _, _, _, info = step(boxed, state, np.zeros((8, 3), np.float32))
    np.testing.assert_array_equal(info["contacts"], [True, False, False, False])
    # Building rows y in [21, 22) m: the footprint (y up to 20.5) stays clear until it moves left.
    walled = episode(hand_world(building_rows=(84, 88)))
    state, _ = reset(walled, jax.random.key(0))
    _, _, _, _, info = step(walled, state, STRAIGHT)
    assert not bool(info["contacts"][2])
    # A quarter circle of radius 0.8 m to the left: facing +y at (5.8, 20.8), the footprint reaches y = 21.55.
    left = np.tile(np.array([0.8, 0.8, np.pi / 2], np.float32), (8, 1))
    state, _, rewards, _, info = step(walled, state, left)
    assert bool(info["contacts"][2]) and float(rewards["collision"]) == 1.0
    # Road columns x in [7, 8) m: reached after the first 1.5 m.
    road = episode(hand_world(road_cols=(28, 32)))
    state, _ = reset(road, jax.random.key(0))
    _, _, rewards, _, info = step(road, state, STRAIGHT)
    np.testing.assert_array_equal(info["contacts"], [False, False, False, True])
    assert float(rewards["deviation"]) == 1.0 and float(rewards["collision"]) == 0.0


def test_bad_trajectories_stop_the_agent_and_are_flagged():
    params = episode(hand_world())
    state, _ = reset(params, jax.random.key(0))
    nan = STRAIGHT.copy()
    nan[3, 1] = np.nan
    for bad in (nan, np.full((8, 3), np.inf, np.float32)):
        new, obs, rewards, done, info = step(params, state, bad)
        assert bool(info["invalid_action"])
        np.testing.assert_allclose(new.pose, state.pose)
        assert all(np.isfinite(np.asarray(x, np.float64)).all() for x in (
            new.pose, new.velocity, new.progress_m, new.driven_m, obs.gnss_pose))
    huge = np.full((8, 3), 1e30, np.float32)
    new, _, _, _, info = step(params, state, huge)
    assert np.isfinite(np.asarray(new.pose)).all() and not bool(info["invalid_action"])
    assert float(new.driven_m) <= 1.5 + 1e-4
    # A wrong shape is caught while tracing: a zero (stop) trajectory and the flag.
    for shape in ((8, 2), (0, 3)):
        safe, invalid = env.sanitize_trajectory(jnp.ones(shape, jnp.float32))
        assert bool(invalid) and not np.asarray(safe).any()
        np.testing.assert_allclose(env.track_motion(safe, 1.5, 5)[-1], np.zeros(3))


def test_leaving_corridor_ends_episode_and_finished_state_freezes():
    params = episode(hand_world())
    state, _ = reset(params, jax.random.key(0))
    # Turn left in place, then drive straight (now away from the route): lateral offsets 1.5,
    # 3.0, 4.5, 6.0 m -> the corridor (5 m) is left on the 4th straight decision.
    left = np.tile(np.array([0.0, 0.0, np.pi / 2], np.float32), (8, 1))
    state, _, rewards, done, info = step(params, state, left)
    assert float(state.pose[2]) == pytest.approx(np.pi / 2, abs=1e-4)
    for k in range(5):  # noqa: B007 -- k is read after the loop: the decision that ended the episode
        state, _, rewards, done, info = step(params, state, STRAIGHT)
        if bool(done):
            break
    assert k == 3 and bool(state.out_of_corridor) and float(rewards["deviation"]) == 1.0
    assert float(state.pose[1]) == pytest.approx(26.0, abs=1e-3)
    frozen, _, rewards, done, info = step(params, state, STRAIGHT)
    np.testing.assert_allclose(frozen.pose, state.pose)
    assert bool(done) and float(rewards["completion"]) == 0.0 and int(frozen.t) == int(state.t)


def test_reaching_goal_ends_episode():
    params = episode(hand_world(), start=(5.0, 20.0, 0.0), goal=(8.0, 20.0))
    state, _ = reset(params, jax.random.key(0))
    state, _, _, done, _ = step(params, state, STRAIGHT)        # at 6.5: 1.5 m away
    assert not bool(done)
    state, _, _, done, info = step(params, state, STRAIGHT)     # reaches within 1 m on the way
    assert bool(done) and bool(state.reached_goal) and not bool(state.out_of_corridor)
    assert float(info["route_completion"]) > 0.95


def test_arrival_at_95_percent_route_completion_ends_episode():
    """70 m route; the goal disc shrunk to 1 cm: arrival is route completion > 0.95 (66.5 m)."""
    config = dataclasses.replace(CONFIG, goal_radius_m=0.01)
    params = episode(hand_world(), config=config)
    state, _ = reset(params, jax.random.key(0))
    for decision in range(1, 50):  # noqa: B007 -- read after the loop: the decision that ended the episode
        state, _, _, done, info = step(params, state, STRAIGHT)
        if bool(done):
            break
    # 1.5 m per decision: 44 decisions reach 66.0 m (0.943), the 45th 67.5 m (0.964).
    assert decision == 45 and bool(state.reached_goal) and not bool(state.out_of_corridor)
    assert float(info["route_completion"]) == pytest.approx(67.5 / 70.0, abs=1e-3)
    assert float(state.pose[0]) == pytest.approx(72.5, abs=1e-3)          # 2.5 m short of the goal


def test_time_limit_is_horizon_factor_times_nominal_expert_time():
    params = episode(hand_world())
    # 70 m at 2.0 m/s = 35 s = 70 decisions; x 1.3 = 91 + 10 margin.
    assert int(params.time_limit) == 101


def test_app_route_noise_within_bounds():
    config = dataclasses.replace(CONFIG, route_noise="app")
    t = np.linspace(0, 1, 400)
    reference = np.concatenate([np.stack([t * 60, np.zeros_like(t)], -1),
                                np.stack([np.full_like(t, 60.0), t * 50], -1)[1:]])
    for seed in range(12):
        nav, magnitude = env.app_route(reference, np.random.default_rng(seed), config)
        assert 2.0 <= magnitude <= 10.0
        dist = np.abs(geometry.project(reference, nav).lateral_m)
        # No vertex further than A (+ the Douglas-Peucker tolerance) from the true route ...
        assert dist.max() <= magnitude + config.app_simplify_m + 1e-6
        # ... and the route really is displaced (segment shifts are >= 0.35 A before jitter).
        assert dist.max() >= 0.05 * magnitude
    params = episode(hand_world(), config=config, seed=3)
    again = episode(hand_world(), config=config, seed=3)
    np.testing.assert_array_equal(params.nav_route, again.nav_route)
    sim = episode(hand_world())
    n = int(sim.nav_route_len)
    reference = geometry.check_polyline(np.asarray(sim.reference_route))   # drops the padding
    assert np.abs(geometry.project(reference, np.asarray(sim.nav_route[:n])).lateral_m).max() < 0.06


def test_gnss_noise_statistics_and_seeding():
    params = episode(hand_world())
    params = params.replace(gnss_noise_std=jnp.array([2.0, 2.0, 0.0]))
    errors = []
    for k in range(200):
        _, obs = reset(params, jax.random.key(k))
        errors.append(np.asarray(obs.gnss_pose - obs.pose))
    errors = np.array(errors)
    assert 1.7 < errors[:, :2].std() < 2.3 and abs(errors[:, :2].mean()) < 0.3
    assert np.all(errors[:, 2] == 0.0)
    _, again = reset(params, jax.random.key(199))
    np.testing.assert_array_equal(again.gnss_pose, obs.gnss_pose)


def test_vmapped_batch_matches_single_episodes():
    a = episode(hand_world(objects=[(6.8, 20.0, 0.3, 0.3, 0)]))
    b = episode(hand_world(), start=(5.0, 25.0, 0.0), goal=(75.0, 25.0))
    batch = jax.tree.map(lambda x, y: jnp.stack([x, y]), a, b)
    keys = jax.random.split(jax.random.key(0), 2)
    states, _ = env.batch_reset(batch, keys)
    trajs = jnp.stack([STRAIGHT, STRAIGHT])
    states, _, rewards, _, info = env.batch_step(batch, states, trajs)
    single, _ = reset(b, keys[1])
    single, _, r1, _, i1 = step(b, single, STRAIGHT)
    np.testing.assert_allclose(states.pose[1], single.pose, atol=1e-6)
    np.testing.assert_array_equal(info["contacts"][1], i1["contacts"])
    assert bool(info["contacts"][0, 0]) and not bool(info["contacts"][1, 0])


def test_same_seed_same_episode_different_seed_different_episode():
    config = dataclasses.replace(CONFIG, task="socialnav", split="test")
    a, b = env.make_episode(config, 5), env.make_episode(config, 5)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)):
        np.testing.assert_array_equal(x, y)
    other = env.make_episode(config, 6)
    assert not np.array_equal(a.start_pose, other.start_pose)
    assert int(a.pedestrians.valid.sum()) in range(10, 21)


@pytest.mark.slow
def test_same_seed_same_rollout_with_rendering():
    config = dataclasses.replace(CONFIG, task="socialnav", render=True)
    params = jax.device_put(env.make_episode(config, 5))

    def roll(p):
        state, _ = env.reset(p, jax.random.key(3))

        def body(s, _):
            s, obs, r, _, info = env.step(p, s, STRAIGHT)
            return s, (s.pose, info["contacts"], obs.images)

        return jax.lax.scan(body, state, None, length=6)[1]

    run = jax.jit(roll)
    first, second = run(params), run(params)
    for x, y in zip(first, second):
        np.testing.assert_array_equal(x, y)
    assert first[2].shape == (6, 4, 8, 8, 3) and first[2].dtype == jnp.uint8


def test_bad_config_values_raise():
    with pytest.raises(ValueError, match="task"):
        env.EnvConfig(task="fly")
    with pytest.raises(ValueError, match="split"):
        env.EnvConfig(split="val")
    with pytest.raises(ValueError, match="route_noise"):
        env.EnvConfig(route_noise="gps")
    with pytest.raises(ValueError, match="seeds"):
        env.make_params(CONFIG, [])
