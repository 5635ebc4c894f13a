"""A hand-made episode dataset whose every value the tests can recompute.

Each episode drives the L-shaped reference route (0,0) -> (20,0) -> (20,30) at 1.5 m per step,
heading along the route. The nav-app route is the same L shifted 1 m north on its first leg.
GNSS poses are the true poses plus (0.3, -0.2, 0.05). Image pixels encode who they are:
red = 10 * step + 1, green = 100 * camera + 50 * episode, blue = 7 * dataset tag.
"""
import types

import numpy as np
import pytest

from urbanvla_jax.data import episodes as E

REFERENCE = np.array([[0.0, 0.0], [20.0, 0.0], [20.0, 30.0]])
NAV = np.array([[0.0, 1.0], [20.0, 1.0], [20.0, 30.0]])
GNSS_OFFSET = np.array([0.3, -0.2, 0.05])
SPEED = 1.5
STEPS = 20
N = 4


def true_pose(step):
    """World pose at a step: arc 1.5 * step along REFERENCE."""
    arc = SPEED * step
    if arc <= 20.0:
        return np.array([arc, 0.0, 0.0])
    return np.array([20.0, arc - 20.0, np.pi / 2])


def ego(poses, origin):
    """Hand SE(2): world poses (K, 3) in the frame of `origin` (3,)."""
    c, s = np.cos(origin[2]), np.sin(origin[2])
    d = poses[:, :2] - origin[:2]
    yaw = np.angle(np.exp(1j * (poses[:, 2] - origin[2])))
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], yaw], -1)


def future(step, steps=STEPS):
    idx = np.minimum(np.arange(step + 1, step + 1 + N), steps - 1)
    return ego(np.stack([true_pose(i) for i in idx]), true_pose(step))


def image(step, episode, tag, cameras=2, size=(8, 8)):
    out = np.zeros((cameras, *size, 3), np.uint8)
    for c in range(cameras):
        out[c] = (10 * step + 1, 100 * c + 50 * episode, 7 * tag)
    return out


def write_hand_dataset(root, *, episodes=2, steps=STEPS, tag=0, cameras=2, size=(8, 8), terminal=True):
    info = E.DatasetInfo(source="sim", split="train", num_waypoints=N, decision_dt_s=0.5,
                         cameras=tuple(E.CameraInfo(n, a, size[0], size[1], 90.0)
                                       for n, a in list(zip(("front", "left"), (0.0, np.pi / 2)))[:cameras]))
    writer = E.DatasetWriter(root, info)
    for ep in range(episodes):
        records = []
        for t in range(steps):
            pose = true_pose(t)
            records.append(E.StepRecord(
                images=image(t, ep, tag, cameras, size), pose=pose.astype(np.float32),
                gnss_pose=(pose + GNSS_OFFSET).astype(np.float32),
                reference_route_id=E.route_id(ep, "reference"), nav_route_id=E.route_id(ep, "nav"),
                action=(future(t, steps) + [0.1, 0.0, 0.0]).astype(np.float32),
                expert_trajectory=future(t, steps).astype(np.float32),
                reward_terms=E.RewardTerms(SPEED / 50.0, t == 4, t == 6), done=terminal and t == steps - 1,
                time_s=0.5 * t))
        writer.write_episode(ep, records, {E.route_id(ep, "reference"): REFERENCE, E.route_id(ep, "nav"): NAV})
    writer.finalize(expected_episodes=episodes)
    return str(root)


@pytest.fixture
def hand():
    """The helpers above, for test modules (which cannot import this conftest by name)."""
    return types.SimpleNamespace(REFERENCE=REFERENCE, NAV=NAV, GNSS_OFFSET=GNSS_OFFSET, N=N, STEPS=STEPS,
                                 true_pose=true_pose, future=future, write=write_hand_dataset)


@pytest.fixture
def hand_dataset(tmp_path):
    return write_hand_dataset(tmp_path / "hand")
