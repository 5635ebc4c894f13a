"""Closed-loop evaluation: route-follower geometry by hand, policy specs, table rows, CLI (slow)."""
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from urbanvla_jax.evaluation import closed_loop
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import route_follower

follow = jax.jit(route_follower.route_follower_trajectory)


def _padded_route(points, length=16):
    points = np.asarray(points, np.float32)
    out = np.repeat(points[-1:], length, 0)
    out[: len(points)] = points
    return jnp.asarray(out), jnp.int32(len(points))


def test_route_follower_pure_pursuit_by_hand():
    route, n = _padded_route([[0.0, 0.0], [50.0, 0.0], [100.0, 0.0]])
    # Pose 1 m left of the route at s = 10: carrot (13, 0) is (3, -1) in the ego frame,
    # curvature 2 y / d^2 = -0.2; 1.5 m of that arc in the next decision, then straight on.
    traj = np.asarray(follow(jnp.array([10.0, 1.0, 0.0]), route, n))
    k, theta = -0.2, -0.2 * 1.5
    first = np.array([np.sin(theta) / k, (1 - np.cos(theta)) / k])
    np.testing.assert_allclose(traj[0], [*first, theta], atol=1e-5)
    later = first + 1.5 * np.arange(8)[:, None] * np.array([np.cos(theta), np.sin(theta)])
    np.testing.assert_allclose(traj[:, :2], later, atol=1e-4)
    np.testing.assert_allclose(traj[:, 2], theta, atol=1e-6)


def test_route_follower_stops_at_the_route_end_and_handles_heading():
    route, n = _padded_route([[0.0, 0.0], [0.0, 20.0]])
    # Facing north at 0.6 m before the end: the next decision drives the remaining 0.6 m.
    traj = np.asarray(follow(jnp.array([0.0, 19.4, np.pi / 2]), route, n))
    np.testing.assert_allclose(traj[0], [0.6, 0.0, 0.0], atol=1e-4)


def test_format_row_uses_spl_for_pointnav_and_sns_for_socialnav():
    result = {"policy": "expert", "task": "pointnav", "split": "test", "route_noise": "sim",
              "episodes": 50, "sr": 0.96, "spl": 0.9, "sns": 0.7, "cost": 0.25, "rc": 0.98}
    header, row = closed_loop.format_row(result).splitlines()
    assert header.split()[4:] == ["ablate", "N", "SR", "SPL", "Cost", "RC"]
    assert row.split()[4:] == ["none", "50", "0.960", "0.900", "0.25", "0.980"]
    header, row = closed_loop.format_row({**result, "task": "socialnav", "ablation": "cameras"}).splitlines()
    assert header.split()[7] == "SNS" and row.split()[7] == "0.700" and row.split()[4] == "cameras"


def test_shift_route_sideways_by_hand():
    # East then north: a straight leg moves 3 m along its left normal, the corner along the mean
    # of both legs' normals (0, 1) and (-1, 0), normalised; the padding repeats the new end.
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [10.0, 10.0], [10.0, 10.0]], np.float32)
    out = closed_loop.shift_route_sideways(route, 3, 3.0)
    r = 3.0 / np.sqrt(2.0)
    np.testing.assert_allclose(out, [[0, 3], [10 - r, r], [7, 10], [7, 10], [7, 10]], atol=1e-5)
    np.testing.assert_allclose(closed_loop.shift_route_sideways(route, 3, -2.0)[0], [0, -2], atol=1e-6)


class _Recorder:
    """A policy that keeps what it was given and how often it was reset."""

    def __init__(self):
        self.seen, self.resets = [], 0

    def reset(self, batch_size):
        self.resets += 1

    def __call__(self, observation):
        self.seen.append(observation)
        return jnp.zeros((observation.images.shape[0], 8, 3))


def _observation(batch=2):
    route = np.zeros((batch, 16, 2), np.float32)
    route[:, :, 0] = np.minimum(np.arange(16), 5) * 4.0          # 0 .. 20 m east, then padding
    images = np.random.default_rng(0).integers(0, 255, (batch, 4, 8, 8, 3), dtype=np.uint8)
    privileged = env_lib.Privileged(pose=jnp.zeros((batch, 3)), progress_m=jnp.zeros(batch),
                                    ped_xy=jnp.zeros((batch, 1, 2)), ped_velocity=jnp.zeros((batch, 1, 2)),
                                    ped_valid=jnp.zeros((batch, 1), bool))
    return env_lib.Observation(images=jnp.asarray(images), pose=jnp.zeros((batch, 3)),
                               gnss_pose=jnp.zeros((batch, 3)), nav_route=jnp.asarray(route),
                               nav_route_len=jnp.full((batch,), 6, jnp.int32), privileged=privileged)


def test_ablations_take_one_input_away():
    obs = _observation()
    for ablation in ("cameras", "history", "route"):
        inner = _Recorder()
        policy = closed_loop.AblatedPolicy(inner, ablation)
        policy.reset(2)
        policy(obs)
        policy(obs)
        seen = inner.seen[-1]
        if ablation == "cameras":
            assert np.all(np.asarray(seen.images) == closed_loop.GREY)
        else:
            np.testing.assert_array_equal(seen.images, obs.images)
        # history: a reset before every decision, so the policy only ever has the newest frame.
        assert inner.resets == (3 if ablation == "history" else 1)
        route = np.asarray(seen.nav_route)
        if ablation == "route":
            np.testing.assert_allclose(route[:, :, 1], closed_loop.ROUTE_SHIFT_M, atol=1e-6)
            np.testing.assert_allclose(route[:, :, 0], np.asarray(obs.nav_route)[:, :, 0], atol=1e-6)
        else:
            np.testing.assert_array_equal(route, obs.nav_route)
        np.testing.assert_array_equal(seen.gnss_pose, obs.gnss_pose)
    with pytest.raises(ValueError, match="ablate: expected one of"):
        closed_loop.AblatedPolicy(_Recorder(), "lidar")


def test_route_ablation_moves_the_blind_follower():
    # The route follower on a route shifted 3 m left steers left; on the true route, straight.
    obs = _observation(batch=1)
    plain = np.asarray(route_follower.RouteFollower()(obs))
    shifted = np.asarray(closed_loop.AblatedPolicy(route_follower.RouteFollower(), "route")(obs))
    np.testing.assert_allclose(plain[0, :, 1], 0.0, atol=1e-3)
    assert shifted[0, -1, 1] > 0.2 and shifted[0, -1, 2] > 0.2


def test_cli_rejects_unknown_task():
    with pytest.raises(SystemExit):
        closed_loop.main(["--policy", "expert", "--task", "fly"])


@pytest.mark.slow
def test_cli_end_to_end_on_c_turn(tmp_path):
    out = tmp_path / "result.json"
    result = closed_loop.main(["--policy", "expert", "--task", "pointnav", "--split", "c_turn",
                            "--episodes", "2", "--batch", "2", "--image-size", "16",
                            "--json", str(out)])
    saved = json.loads(out.read_text())
    for key in ("task", "split", "route_noise", "episodes", "sr", "spl", "sns", "cost", "rc",
                "per_episode"):
        assert key in saved
    assert saved["episodes"] == 2 and len(saved["per_episode"]) == 2
    assert saved["sr"] == result["sr"] == 1.0


def test_the_result_records_the_image_size_the_cameras_rendered():
    config = env_lib.EnvConfig(task="pointnav", split="test", render=False,
                               camera=render_lib.CameraConfig(height=32, width=32))
    result = closed_loop.evaluate(config, "route_follower", 1, seed=3, batch=1, show_progress=False)
    assert result["image_size"] == [32, 32]
