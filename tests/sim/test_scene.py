"""Scene features against hand computations: walkway fields, nearest objects and pedestrians in
the robot's frame, and what the oracle-perception policy is handed in the simulator."""
import sys
from pathlib import Path

import jax
import numpy as np

from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import scene, walkway

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_env import CONFIG, hand_world  # noqa: E402  (the env tests' flat sidewalk world)

W = walkway.NUM_GEOMETRY
OBJ = len(scene.OBJECT_FIELDS)
PED = len(scene.PEDESTRIAN_FIELDS)


def test_features_by_hand():
    # A cylinder (r 0.3) at (10, 21) and a box (half 0.4 x 0.3) at (8, 18); the robot at (6, 20)
    # facing +y (yaw pi/2): world +x is its right (-y), world +y its forward (+x).
    world = hand_world(objects=[(10.0, 21.0, 0.3, 0.3, 0), (8.0, 18.0, 0.4, 0.3, 1)])
    route = walkway.ReferenceRoute.create(np.stack([np.linspace(0.0, 60.0, 61), np.full(61, 20.0)], -1))
    pose = np.array([[6.0, 20.0, np.pi / 2]])
    peds = np.array([[[6.0, 23.0], [0.0, 0.0]]])
    velocity = np.array([[[1.0, 0.0], [0.0, 0.0]]])
    f = scene.scene_features(world, route, pose, peds, velocity, np.array([[True, False]]))[0]
    assert f.shape == (scene.NUM_FEATURES,)
    np.testing.assert_allclose(f[:W], walkway.walkway_geometry(world, route, pose)[0])
    objects = f[W:W + scene.NEAREST_OBJECTS * OBJ].reshape(-1, OBJ)
    # Nearest first: the box (distance sqrt(8)) at ego (-2, -2), the cylinder (sqrt(17)) at (1, -4).
    np.testing.assert_allclose(objects[0], [-2.0, -2.0, 0.5, 1.0], atol=1e-5)
    np.testing.assert_allclose(objects[1], [1.0, -4.0, np.hypot(0.3, 0.3), 1.0], atol=1e-5)
    np.testing.assert_array_equal(objects[2:], 0.0)            # the world holds no more
    pedestrians = f[-scene.NEAREST_PEDESTRIANS * PED:].reshape(-1, PED)
    # 3 m ahead, walking world +x, i.e. to the robot's right; the invalid one is left out.
    np.testing.assert_allclose(pedestrians[0], [3.0, 0.0, 0.0, -1.0, 1.0], atol=1e-5)
    np.testing.assert_array_equal(pedestrians[1:], 0.0)


class _Recorder:
    def __init__(self):
        self.seen = None

    def reset(self, batch_size):
        del batch_size

    def __call__(self, observation):
        self.seen = observation
        return np.zeros((len(observation["images"]), 8, 3), np.float32)


def test_the_oracle_policy_is_handed_the_scene_of_its_true_pose():
    route = np.stack([np.linspace(5.0, 75.0, 50), np.full(50, 20.0)], -1)
    one = env_lib.make_task_params(CONFIG, hand_world(), np.array([5.0, 21.5, 0.0]), np.array([75.0, 20.0]), route, 0)
    params = jax.device_put(env_lib.stack([one, one]))
    _, obs = env_lib.batch_reset(params, jax.vmap(jax.random.key)(np.arange(2, dtype=np.uint32)))
    inner = _Recorder()
    policy = scene.SceneObserved(inner)
    policy.bind(params)
    policy(obs)
    features = inner.seen["scene"]
    assert features.shape == (2, scene.NUM_FEATURES)
    np.testing.assert_allclose(features[:, 0], -1.5, atol=1e-4)     # the route 1.5 m to the right
    np.testing.assert_array_equal(inner.seen["gnss_pose"], np.asarray(obs.gnss_pose))
