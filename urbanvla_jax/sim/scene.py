"""What perception is to recover, as numbers: the privileged scene features of a robot pose.

One vector of ``NUM_FEATURES`` float32 per pose, in the robot's egocentric frame (x forward,
y left; metres, radians, metres per second), laid out as

* ``walkway``: the six ``sim.walkway.GEOMETRY_FIELDS`` of the reference route (where the walkway
  runs, where it turns, which side the road is on);
* ``objects``: the ``NEAREST_OBJECTS`` static objects nearest the robot, nearest first, each
  (x, y, radius, present): centre and bounding radius in metres, present 1.0 (0.0 for empty rows,
  all of whose fields are 0);
* ``pedestrians``: the ``NEAREST_PEDESTRIANS`` nearest pedestrians, each (x, y, vx, vy, present):
  position in metres and velocity in metres per second in the robot's frame.

Collected simulator episodes store it per step (``data.episodes.StepRecord.scene``): the targets
of perception's auxiliary heads, and the input of the oracle-perception diagnostic (a policy given
what cameras could at best tell it, to measure the ceiling of labels + controller + imitation).
Numpy, outside jit.
"""
from __future__ import annotations

import jax
import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.keys import OBSERVATION_KEYS, SCENE_KEY
from urbanvla_jax.sim import walkway as walkway_lib
from urbanvla_jax.sim.world import World

NEAREST_OBJECTS = 4
NEAREST_PEDESTRIANS = 4
OBJECT_FIELDS = ("x", "y", "radius", "present")
PEDESTRIAN_FIELDS = ("x", "y", "vx", "vy", "present")
NUM_FEATURES = (walkway_lib.NUM_GEOMETRY + NEAREST_OBJECTS * len(OBJECT_FIELDS)
                + NEAREST_PEDESTRIANS * len(PEDESTRIAN_FIELDS))
# Divisors that bring each feature to O(1) for a network's input (corner distance, capped at
# 30 m, by 10; positions by 5 m; everything else as it is).
_WALKWAY_SCALE = (1.0, 1.0, 1.0, 1.0, 10.0, 1.0)
_OBJECT_SCALE = (5.0, 5.0, 1.0, 1.0)
_PEDESTRIAN_SCALE = (5.0, 5.0, 1.0, 1.0, 1.0)
SCALE = np.asarray(_WALKWAY_SCALE + _OBJECT_SCALE * NEAREST_OBJECTS + _PEDESTRIAN_SCALE * NEAREST_PEDESTRIANS,
                   np.float32)


def _nearest(poses: np.ndarray, xy: np.ndarray, valid: np.ndarray, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (N, count) of the ``count`` valid points xy (N, K, 2) nearest each pose and whether
    each is a real one (N, count) bool."""
    dist = np.where(valid, np.sum((xy - poses[:, None, :2]) ** 2, -1), np.inf)
    if dist.shape[1] < count:
        dist = np.pad(dist, ((0, 0), (0, count - dist.shape[1])), constant_values=np.inf)
    order = np.argsort(dist, axis=1, kind="stable")[:, :count]
    present = np.isfinite(np.take_along_axis(dist, order, 1))
    return np.minimum(order, xy.shape[1] - 1), present


def scene_features(world: World, route: walkway_lib.ReferenceRoute, poses, ped_xy=None, ped_velocity=None,
                   ped_valid=None) -> np.ndarray:
    """Scene features (N, NUM_FEATURES) float32 of robot poses (N, 3) world [x, y, yaw].

    world: the episode's ``World`` (numpy); route: its reference route; ped_xy / ped_velocity
    (N, P, 2) world metres and m/s and ped_valid (N, P) bool: the pedestrians at each pose's time
    (None: there are none).
    """
    poses = np.atleast_2d(np.asarray(poses, np.float64))
    n = len(poses)
    walkway = walkway_lib.walkway_geometry(world, route, poses)
    obj_xy = np.broadcast_to(np.asarray(world.object_xy, np.float64), (n, *np.shape(world.object_xy)))
    obj_valid = np.broadcast_to(np.asarray(world.object_valid, bool), obj_xy.shape[:2])
    index, present = _nearest(poses, obj_xy, obj_valid, NEAREST_OBJECTS)
    xy = geometry.world_to_ego_points(np.take_along_axis(obj_xy, index[..., None], 1), poses)
    radius = np.linalg.norm(np.asarray(world.object_size, np.float64), axis=-1)[index]
    objects = np.where(present[..., None], np.concatenate([xy, radius[..., None], np.ones_like(radius)[..., None]], -1),
                       0.0)
    if ped_xy is None:
        pedestrians = np.zeros((n, NEAREST_PEDESTRIANS, len(PEDESTRIAN_FIELDS)))
    else:
        ped_xy, ped_velocity = np.asarray(ped_xy, np.float64), np.asarray(ped_velocity, np.float64)
        index, present = _nearest(poses, ped_xy, np.asarray(ped_valid, bool), NEAREST_PEDESTRIANS)
        xy = geometry.world_to_ego_points(np.take_along_axis(ped_xy, index[..., None], 1), poses)
        heading_only = poses * np.array([0.0, 0.0, 1.0])              # velocities rotate, not translate
        v_ego = geometry.world_to_ego_points(np.take_along_axis(ped_velocity, index[..., None], 1), heading_only)
        pedestrians = np.where(present[..., None],
                               np.concatenate([xy, v_ego, np.ones_like(xy[..., :1])], -1), 0.0)
    return np.concatenate([walkway, objects.reshape(n, -1), pedestrians.reshape(n, -1)], -1).astype(np.float32)


def _route_of(params, b: int) -> walkway_lib.ReferenceRoute:
    """Episode b's reference route of batched EnvParams, without its padding."""
    arc = np.asarray(params.reference_arc[b], np.float64)
    count = int(np.searchsorted(arc, float(params.reference_length_m[b]) - 1e-6)) + 1
    return walkway_lib.ReferenceRoute.create(np.asarray(params.reference_route[b], np.float64)[:count])


class SceneObserved:
    """A learned policy that reads the scene features (``InputSpec.scene_scale``), driven in the
    simulator: ``bind`` takes the batch's worlds and reference routes, and each observation is
    handed on as a mapping with ``scene`` (B, NUM_FEATURES) added, computed from its privileged
    state. Other attributes are the policy's."""

    def __init__(self, policy):
        self.policy = policy
        self._episodes: list[tuple[World, walkway_lib.ReferenceRoute]] = []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def bind(self, params) -> None:
        seeds = np.asarray(params.seed)
        self._episodes = [(episode_world(params.world, b), _route_of(params, b)) for b in range(len(seeds))]

    def reset(self, batch_size: int) -> None:
        self.policy.reset(batch_size)

    def __call__(self, observation):
        if not self._episodes:
            raise ValueError("SceneObserved: call bind(params) with the batch's EnvParams first (the scene "
                             "features are the simulator's)")
        seen = observation.privileged
        pose, ped_xy = np.asarray(seen.pose), np.asarray(seen.ped_xy)
        ped_velocity, ped_valid = np.asarray(seen.ped_velocity), np.asarray(seen.ped_valid)
        scene = np.concatenate([scene_features(world, route, pose[b:b + 1], ped_xy[b:b + 1], ped_velocity[b:b + 1],
                                               ped_valid[b:b + 1])
                                for b, (world, route) in enumerate(self._episodes)])
        inputs = {k: getattr(observation, k) for k in OBSERVATION_KEYS}
        return self.policy({**inputs, SCENE_KEY: scene})


def episode_world(world: World, b: int) -> World:
    """Episode b's ``World`` of a batched one, as numpy arrays."""
    return jax.tree.map(lambda a: np.asarray(a[b]), world)
