"""PointNav / SocialNav environment: pure functional `reset` / `step`, jit- and vmap-able.

Task generation (world, start, goal, reference route, nav-app route, pedestrian paths) is numpy
and runs once per episode *outside* jit: `make_params(config, seeds)` returns a batched
`EnvParams` pytree. Everything after that is JAX: `reset(params, rng)` and
`step(params, state, trajectory)` are pure, so `jax.jit(jax.vmap(step))` steps a batch of
episodes at once.

Dynamics: the policy acts at 2 Hz with a *timed trajectory*: N egocentric waypoints (x forward,
y left, yaw; metres, radians, in the frame of the current pose), waypoint i being where the robot
is to be i decisions (i x 0.5 s) from now. One tracking controller, `track_motion`, turns it into
the next decision's motion: the circular arc tangent to the current heading through waypoint 1
(forward, or backing up when waypoint 1 lies behind), at most 1.5 m of it; turning in place to
waypoint 1's yaw when waypoint 1 is within 5 cm of the robot (a trajectory that stops, stops).
The wheelchair (1.5 m x 1.0 m footprint, centred on the pose) drives that motion at a constant
speed for 5 substeps of 0.1 s, its heading following the path's tangent. Each substep checks contacts
with objects (exact footprint-vs-disc / separating-axis box tests against the decision's nearest
objects), pedestrians (footprint vs disc), buildings and the road (footprint samples on the
raster; crosswalks are walkable). Contacts never end an episode; arriving (within goal_radius_m
of the goal, or past arrival_completion of the reference route: MetaUrban's success threshold,
so that an agent that has succeeded cannot fail by driving on), leaving the 5 m route corridor
(distance to the reference route near the current progress), or the horizon do. A malformed
trajectory (wrong shape, NaN/inf) makes the agent stop for that decision and sets
`info["invalid_action"]`; the state stays finite.

Pedestrians (SocialNav) walk stretches of the agent's route both ways and, unlike MetaUrban's,
give way to the agent by default (`PedestrianConfig.react_to_agent`).
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import cv2
import flax
import jax
import jax.numpy as jnp
import numpy as np
import scipy.ndimage

from urbanvla_jax import geometry
from urbanvla_jax.sim import metrics as metrics_lib
from urbanvla_jax.sim import pedestrians as peds_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import world as world_lib

TASKS = ("pointnav", "socialnav")
# Bumped whenever a change makes the same seeds simulate differently (collected datasets are
# cached under it); 2: arrival at arrival_completion of the route; 3: timed trajectories
# executed by `track_motion`; 4: its curvature capped, the noisy expert swerving only moving plans.
SIM_VERSION = 4
ROUTE_NOISES = ("sim", "app")
SPLITS = tuple(world_lib.SPLITS) + ("c_turn",)
CONTACT_KINDS = ("object", "pedestrian", "building", "road")

_ROAD = int(world_lib.Semantic.ROAD)
_LANE = int(world_lib.Semantic.LANE_MARKING)
_BUILDING = int(world_lib.Semantic.BUILDING)
_WALKABLE = (int(world_lib.Semantic.SIDEWALK), int(world_lib.Semantic.CROSSWALK))


@dataclasses.dataclass(frozen=True)
class EnvConfig:
    """Static environment configuration (hashable; lengths metres, times seconds).

    task: "pointnav" (static objects) | "socialnav" (plus pedestrians).
    split: world split, one of world.SPLITS or "c_turn" (the named scenario).
    route_noise: "sim" accurate nav route | "app" coarse, offset, noisy map-app route.
    gnss_noise_m, gnss_yaw_noise_rad: std of white noise on `Observation.gnss_pose`.
    horizon_factor: episode time limit = factor x the expert's nominal time for the route
        (route length / expert_speed_mps) + horizon_margin_steps.
    goal_radius_m, arrival_completion: the agent has arrived (`reached_goal`, the episode ends)
        within goal_radius_m of the goal or once its route completion exceeds arrival_completion.
    """

    task: str = "pointnav"
    split: str = "test"
    route_noise: str = "sim"
    gnss_noise_m: float = 0.0
    gnss_yaw_noise_rad: float = 0.0
    camera: render_lib.CameraConfig = render_lib.CameraConfig()
    render: bool = True
    world: world_lib.WorldConfig = world_lib.WorldConfig()
    # Pedestrians give way to the agent (ORCA, full responsibility) as to a 1.3 m disc, i.e.
    # ~0.5 m of personal space around the footprint; MetaUrban's do not: react_to_agent=False
    # reproduces that (the expert's SocialNav SR drops to ~0.88 then).
    pedestrians: peds_lib.PedestrianConfig = peds_lib.PedestrianConfig(react_to_agent=True,
                                                                       agent_radius=1.3)
    pedestrian_count: tuple[int, int] = (10, 20)
    max_pedestrians: int = 20
    decision_hz: float = 2.0
    substeps: int = 5
    max_step_m: float = 1.5
    footprint_m: tuple[float, float] = (1.5, 1.0)     # length (x), width (y)
    corridor_m: float = 5.0
    goal_radius_m: float = 1.0
    arrival_completion: float = metrics_lib.SUCCESS_COMPLETION
    horizon_factor: float = 1.3
    expert_speed_mps: float = 2.0      # below the expert's mean (~2.9 PointNav, ~2.4 SocialNav)
    horizon_margin_steps: int = 10
    reference_step_m: float = 0.5
    reference_points: int = 1024
    nearby_objects: int = 24            # objects checked for contact per decision (nearest)
    nav_route_points: int = 128
    app_simplify_m: float = 3.0
    app_noise_m: tuple[float, float] = (2.0, 10.0)

    def __post_init__(self):
        for name, value, valid in (("task", self.task, TASKS), ("split", self.split, SPLITS),
                                   ("route_noise", self.route_noise, ROUTE_NOISES)):
            if value not in valid:
                raise ValueError(f"{name}: expected one of {valid}, got {value!r}")
        lo, hi = self.pedestrian_count
        if not 0 <= lo <= hi <= self.max_pedestrians:
            raise ValueError(f"pedestrian_count: expected 0 <= lo <= hi <= max_pedestrians="
                             f"{self.max_pedestrians}, got {self.pedestrian_count}")
        lo, hi = self.app_noise_m
        if not 0 <= lo <= hi:
            raise ValueError(f"app_noise_m: expected 0 <= lo <= hi, got {self.app_noise_m}")
        if self.substeps < 1 or self.max_step_m <= 0 or self.corridor_m <= 0:
            raise ValueError("substeps, max_step_m, corridor_m: expected positive, got "
                             f"{self.substeps}, {self.max_step_m}, {self.corridor_m}")

    @property
    def substep_dt(self) -> float:
        return 1.0 / (self.decision_hz * self.substeps)


@flax.struct.dataclass
class EnvParams:
    """One episode's task (batch with a leading axis); built by `make_params`, numpy-side.

    world: the city; start_pose (3,); goal_xy (2,); reference_route (M, 2) world metres padded
    with its end point, reference_arc (M,) arc length at each point, reference_length_m ();
    nav_route (R, 2) the route shown to the policy (world frame, padded with its end point),
    nav_route_len () int32; nav_noise_m () the app-noise magnitude (0 for "sim");
    pedestrians: initial Pedestrians; time_limit () int32 decisions; gnss_noise_std (3,) std of
    the GNSS noise on (x, y, yaw) from the config (an array, so changing it needs no recompile);
    seed () uint32 the episode's seed (what behaviour policies seed their randomness with);
    edge_clearance (Hr, Wr)
    uint8 distance from each raster cell to the nearest non-paved cell in decimetres (privileged,
    for the expert; capped at 25.5 m).
    """

    world: world_lib.World
    start_pose: jax.Array
    goal_xy: jax.Array
    reference_route: jax.Array
    reference_arc: jax.Array
    reference_length_m: jax.Array
    nav_route: jax.Array
    nav_route_len: jax.Array
    nav_noise_m: jax.Array
    pedestrians: peds_lib.Pedestrians
    time_limit: jax.Array
    edge_clearance: jax.Array
    gnss_noise_std: jax.Array
    seed: jax.Array
    config: EnvConfig = flax.struct.field(pytree_node=False)


@flax.struct.dataclass
class EnvState:
    """Dynamic episode state. Accumulators feed `metrics.EpisodeRecord`.

    pose (3,) world [x, y, yaw]; velocity (2,) world m/s; pedestrians; key PRNG key (GNSS
    noise); t () int32 decisions taken; progress_m () route arc reached; driven_m () path
    length; contact_steps (4,) int32 steps with each CONTACT_KINDS contact; close_steps ()
    int32 steps with a pedestrian < 0.5 m; done, reached_goal, out_of_corridor () bool.
    """

    pose: jax.Array
    velocity: jax.Array
    pedestrians: peds_lib.Pedestrians
    key: jax.Array
    t: jax.Array
    progress_m: jax.Array
    driven_m: jax.Array
    contact_steps: jax.Array
    close_steps: jax.Array
    done: jax.Array
    reached_goal: jax.Array
    out_of_corridor: jax.Array


@flax.struct.dataclass
class Privileged:
    """Ground truth only the expert may read: true pose (3,), route progress () metres,
    pedestrian positions / velocities (P, 2) and validity (P,)."""

    pose: jax.Array
    progress_m: jax.Array
    ped_xy: jax.Array
    ped_velocity: jax.Array
    ped_valid: jax.Array


@flax.struct.dataclass
class Observation:
    """What the policy sees: images (C, H, W, 3) uint8 (front, left, right, rear), pose (3,)
    true world pose, gnss_pose (3,) noised pose, nav_route (R, 2) world metres + nav_route_len
    () int32, and `privileged` (expert only)."""

    images: jax.Array
    pose: jax.Array
    gnss_pose: jax.Array
    nav_route: jax.Array
    nav_route_len: jax.Array
    privileged: Privileged


# ----------------------------------------------------------------------------- geometry (JAX)

def wrap_angle(a):
    """Angles wrapped to (-pi, pi]."""
    return jnp.pi - jnp.mod(jnp.pi - a, 2.0 * jnp.pi)


def ego_to_world(pose, xy):
    """(..., 2) egocentric points -> world, pose (3,)."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return pose[:2] + jnp.stack([c * xy[..., 0] - s * xy[..., 1], s * xy[..., 0] + c * xy[..., 1]], -1)


def world_to_ego(pose, xy):
    """(..., 2) world points -> egocentric frame of pose (3,)."""
    d = xy - pose[:2]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def project_on_route(route, arc, xy):
    """Closest point of xy (2,) on each segment of a padded polyline.

    route (M, 2), arc (M,). Returns (arc position (M-1,), distance (M-1,)) per segment; padding
    segments have zero length and repeat the end point, so they never beat the real end.
    """
    a, b = route[:-1], route[1:]
    d = b - a
    len_sq = jnp.sum(d * d, -1)
    t = jnp.clip(jnp.sum((xy - a) * d, -1) / jnp.maximum(len_sq, 1e-9), 0.0, 1.0)
    closest = a + t[:, None] * d
    dist = jnp.sqrt(jnp.sum((xy - closest) ** 2, -1))
    return arc[:-1] + t * (arc[1:] - arc[:-1]), dist


def footprint_disc_distance(pose, half_extent, centre, radius):
    """Gap (metres, < 0 when overlapping) between the oriented footprint and discs.

    pose (3,); half_extent (2,) (length/2, width/2); centre (..., 2) world; radius (...).
    """
    local = world_to_ego(pose, centre)
    outside = local - jnp.clip(local, -half_extent, half_extent)
    return jnp.sqrt(jnp.sum(outside**2, -1) + 1e-12) - radius


def footprint_box_gap(pose, half_extent, centre, box_half):
    """Separating-axis gap (metres, < 0 iff overlapping) between the footprint and
    axis-aligned boxes centre (..., 2), box_half (..., 2); a lower bound of the distance."""
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    axes = jnp.array([[1.0, 0.0], [0.0, 1.0]])
    axes = jnp.concatenate([axes, jnp.stack([jnp.stack([c, s]), jnp.stack([-s, c])])], 0)  # (4, 2)
    delta = centre - pose[:2]                                                 # (..., 2)
    centre_sep = jnp.abs(delta @ axes.T)                                      # (..., 4)
    r_foot = half_extent[0] * jnp.abs(axes @ jnp.stack([c, s])) + half_extent[1] * jnp.abs(
        axes @ jnp.stack([-s, c]))                                            # (4,)
    r_box = box_half[..., None, 0] * jnp.abs(axes[:, 0]) + box_half[..., None, 1] * jnp.abs(axes[:, 1])
    return jnp.max(centre_sep - r_foot - r_box, -1)


def object_gaps(world, pose, half_extent):
    """(K,) gap from the footprint to each object (+inf for padding rows)."""
    disc = footprint_disc_distance(pose, half_extent, world.object_xy, world.object_size[:, 0])
    box = footprint_box_gap(pose, half_extent, world.object_xy, world.object_size)
    gap = jnp.where(world.object_shape == 1, box, disc)
    return jnp.where(world.object_valid, gap, jnp.inf)


def edge_clearance_at(params, xy):
    """Distance (metres) from world points (..., 2) to the nearest non-paved cell (0 off-map)."""
    world = params.world
    ij = jnp.floor((xy - world.origin) / world.resolution).astype(jnp.int32)
    h, w = params.edge_clearance.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < w) & (ij[..., 1] >= 0) & (ij[..., 1] < h)
    dm = params.edge_clearance[jnp.clip(ij[..., 1], 0, h - 1), jnp.clip(ij[..., 0], 0, w - 1)]
    return jnp.where(inside, dm.astype(jnp.float32) * 0.1, 0.0)


def nearest_objects(world, xy, count: int):
    """The world with only its `count` objects nearest to xy (2,) (object arrays gathered);
    padding rows stay invalid. Contacts within one decision (<= 1.5 m of motion) only involve
    nearby objects, so this keeps per-substep work independent of the object count."""
    dist = jnp.where(world.object_valid, jnp.sum((world.object_xy - xy) ** 2, -1), jnp.inf)
    _, index = jax.lax.top_k(-dist, min(count, dist.shape[0]))
    return world.replace(**{f: getattr(world, f)[index] for f in (
        "object_xy", "object_size", "object_height", "object_shape", "object_category",
        "object_valid")})


def local_route(params, progress_m, behind_m: float = 10.0, points: int = 96):
    """Window of the reference route around the progress: (route (W, 2), arc (W,)).

    The reference route is resampled at a fixed step, so the window starts at index
    (progress - behind_m) / step; W = points covers -behind_m .. +(points * step - behind_m).
    """
    m = params.reference_route.shape[0]
    w = min(points, m)
    start = jnp.floor((progress_m - behind_m) / params.config.reference_step_m).astype(jnp.int32)
    start = jnp.clip(start, 0, m - w)
    route = jax.lax.dynamic_slice(params.reference_route, (start, 0), (w, 2))
    arc = jax.lax.dynamic_slice(params.reference_arc, (start,), (w,))
    return route, arc


def semantic_at(world, xy):
    """Raster class at world points (..., 2); outside the map counts as BUILDING."""
    ij = jnp.floor((xy - world.origin) / world.resolution).astype(jnp.int32)
    h, w = world.semantic.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < w) & (ij[..., 1] >= 0) & (ij[..., 1] < h)
    cls = world.semantic[jnp.clip(ij[..., 1], 0, h - 1), jnp.clip(ij[..., 0], 0, w - 1)]
    return jnp.where(inside, cls.astype(jnp.int32), _BUILDING)


def footprint_samples(half_extent, nx: int = 7, ny: int = 5, inset_m: float = 0.02):
    """(nx*ny, 2) egocentric sample points covering the footprint, its boundary moved in by
    inset_m so that a footprint merely touching a cell edge is not a contact."""
    gx = jnp.linspace(-half_extent[0] + inset_m, half_extent[0] - inset_m, nx)
    gy = jnp.linspace(-half_extent[1] + inset_m, half_extent[1] - inset_m, ny)
    return jnp.stack(jnp.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)


def raster_contacts(world, pose, half_extent):
    """(building, road) bools: any footprint sample on a building / on road or lane marking."""
    cls = semantic_at(world, ego_to_world(pose, footprint_samples(half_extent)))
    return jnp.any(cls == _BUILDING), jnp.any((cls == _ROAD) | (cls == _LANE))


# ----------------------------------------------------------------------------- dynamics

def sanitize_trajectory(trajectory, num_waypoints: int | None = None):
    """(N, 3) trajectory -> (safe (N', 3) float32, invalid () bool).

    A wrong shape (static) or any NaN/inf (dynamic) gives a zero trajectory (agent stops) and
    invalid=True; finite values are clipped to +-50 m so arc lengths cannot overflow.
    """
    trajectory = jnp.asarray(trajectory, jnp.float32)
    good_shape = trajectory.ndim == 2 and trajectory.shape[-1] == 3 and trajectory.shape[0] >= 1
    if num_waypoints is not None:
        good_shape = good_shape and trajectory.shape[0] == num_waypoints
    if not good_shape:
        return jnp.zeros((num_waypoints or 1, 3), jnp.float32), jnp.array(True)
    finite = jnp.all(jnp.isfinite(trajectory))
    safe = jnp.where(finite, jnp.clip(jnp.nan_to_num(trajectory), -50.0, 50.0), 0.0)
    return safe, ~finite


def arc_poses(curvature, arc_m):
    """Egocentric poses (..., 3) at signed arc lengths ``arc_m`` (...,) metres along the circle of
    ``curvature`` (1/m, + = left) tangent to the x axis at the origin (negative arc: backwards)."""
    k = jnp.where(jnp.abs(curvature) < 1e-6, jnp.where(curvature < 0, -1e-6, 1e-6), curvature)
    theta = k * arc_m
    return jnp.stack([jnp.sin(theta) / k, (1.0 - jnp.cos(theta)) / k, theta], -1)


def timed_arc(curvature, arc_m, num_waypoints: int):
    """A timed trajectory (N, 3) that drives ``arc_m`` metres (signed) of the arc of ``curvature``
    in the first decision and then goes on straight at the same speed (forward), or stands
    (after backing up); the behaviours' way of saying "this arc now"."""
    first = arc_poses(curvature, arc_m)
    i = jnp.arange(num_waypoints, dtype=jnp.float32)
    ahead = jnp.maximum(arc_m, 0.0) * i
    xy = first[:2] + ahead[:, None] * jnp.stack([jnp.cos(first[2]), jnp.sin(first[2])])
    return jnp.concatenate([xy, jnp.broadcast_to(first[2], (num_waypoints, 1))], -1)


def track_motion(trajectory, max_step_m: float, substeps: int, max_curvature: float = geometry.MAX_CURVATURE):
    """The tracking controller: egocentric poses (substeps, 3) after each substep of the next
    decision, for a timed trajectory (N, 3) (waypoint i = the pose i decisions ahead).

    The robot drives the arc tangent to its heading that ends at waypoint 1 (curvature
    2 y / (x^2 + y^2), at most ``max_curvature`` 1/m: a sharper one ends on the capped arc, where
    the ray from its centre to waypoint 1 meets it), the shorter way round: forward when waypoint 1
    is ahead, backing up when it is behind; at most ``max_step_m`` of it, at a constant speed,
    heading along the arc's tangent. Within 5 cm of the robot, waypoint 1 asks to turn in place to
    its yaw (wrapped to (-pi, pi]) or to stand still.
    """
    x, y = trajectory[0, 0], trajectory[0, 1]
    d_sq = x * x + y * y
    k = jnp.clip(2.0 * y / jnp.maximum(d_sq, 1e-12), -max_curvature, max_curvature)
    k_safe = jnp.where(jnp.abs(k) < 1e-6, 1e-6, k)
    arc_m = jnp.clip(arc_length_to(k_safe, x, y), -max_step_m, max_step_m)
    frac = jnp.arange(1, substeps + 1, dtype=jnp.float32) / substeps
    spin = jnp.zeros((substeps, 3)).at[:, 2].set(wrap_angle(trajectory[0, 2]) * frac)
    return jnp.where(d_sq < 0.05**2, spin, arc_poses(k_safe, arc_m * frac))


def arc_length_to(curvature, x, y):
    """Signed arc length (m) along the circle of ``curvature`` (non-zero, 1/m) tangent to the x axis
    at the origin to where the ray from its centre through the point (x, y) meets it, the shorter
    way round (negative: backwards)."""
    return jnp.arctan2(curvature * x, 1.0 - curvature * y) / curvature


def route_progress(route, arc, xy, progress_m, corridor_m: float):
    """(new progress (), lateral distance ()) of xy on a (windowed) reference route.

    route (W, 2), arc (W,) from `local_route`. Progress only moves forward, and only within
    [-3, +5] m of the current progress (so a route that doubles back cannot be skipped); lateral
    is the distance to the window, which spans 10 m behind to 38 m ahead of the progress.
    """
    arc_pos, dist = project_on_route(route, arc, xy)
    window = (arc[1:] >= progress_m - 3.0) & (arc[:-1] <= progress_m + 5.0)
    local = jnp.where(window & (dist <= corridor_m), dist, jnp.inf)
    best = jnp.argmin(local)
    ahead = jnp.where(jnp.isfinite(local[best]), arc_pos[best], progress_m)
    return jnp.maximum(progress_m, ahead), jnp.min(dist)


def _observe(params: EnvParams, state: EnvState, key) -> Observation:
    config = params.config
    peds = state.pedestrians
    if config.render:
        images = render_lib.render_cameras(params.world, state.pose, peds.xy, peds.valid, config.camera)
    else:
        cam = config.camera
        images = jnp.zeros((len(cam.azimuths), cam.height, cam.width, 3), jnp.uint8)
    noise = jax.random.normal(key, (3,)) * params.gnss_noise_std
    gnss = state.pose + noise
    gnss = gnss.at[2].set(wrap_angle(gnss[2]))
    return Observation(images=images, pose=state.pose, gnss_pose=gnss, nav_route=params.nav_route,
                       nav_route_len=params.nav_route_len,
                       privileged=Privileged(pose=state.pose, progress_m=state.progress_m,
                                             ped_xy=peds.xy, ped_velocity=peds.velocity,
                                             ped_valid=peds.valid))


def reset(params: EnvParams, rng) -> tuple[EnvState, Observation]:
    """Initial state and observation of one episode. rng: PRNG key (GNSS noise stream)."""
    key, obs_key = jax.random.split(rng)
    state = EnvState(
        pose=jnp.asarray(params.start_pose, jnp.float32), velocity=jnp.zeros(2, jnp.float32),
        pedestrians=params.pedestrians, key=key, t=jnp.zeros((), jnp.int32),
        progress_m=jnp.zeros((), jnp.float32), driven_m=jnp.zeros((), jnp.float32),
        contact_steps=jnp.zeros(len(CONTACT_KINDS), jnp.int32), close_steps=jnp.array(0, jnp.int32),
        done=jnp.array(False), reached_goal=jnp.array(False), out_of_corridor=jnp.array(False))
    route, arc = local_route(params, state.progress_m)
    progress, _ = route_progress(route, arc, state.pose[:2], state.progress_m, params.config.corridor_m)
    state = state.replace(progress_m=progress)
    return state, _observe(params, state, obs_key)


def _substep(params: EnvParams, nearby, carry, target_pose):
    """One 0.1 s physics substep towards target_pose (3,); nearby = (world with the nearest
    objects, local route, local arc) for this decision."""
    config = params.config
    world, route, arc = nearby
    state, contacts, min_ped = carry
    half = jnp.asarray(config.footprint_m, jnp.float32) / 2
    dt = config.substep_dt
    moved = jnp.sqrt(jnp.sum((target_pose[:2] - state.pose[:2]) ** 2))
    velocity = (target_pose[:2] - state.pose[:2]) / dt
    peds = state.pedestrians
    if config.task == "socialnav":
        peds = peds_lib.step(peds, config.pedestrians, dt, agent_xy=target_pose[:2],
                             agent_velocity=velocity)
    obj_gap = jnp.min(object_gaps(world, target_pose, half), initial=jnp.inf)
    ped_gap = jnp.where(peds.valid, footprint_disc_distance(target_pose, half, peds.xy,
                                                            config.pedestrians.radius), jnp.inf)
    ped_gap = jnp.min(ped_gap, initial=jnp.inf)
    building, road = raster_contacts(params.world, target_pose, half)
    hit = jnp.stack([obj_gap < 0.0, ped_gap < 0.0, building, road])
    progress, lateral = route_progress(route, arc, target_pose[:2], state.progress_m,
                                       config.corridor_m)
    state = state.replace(pose=target_pose, velocity=velocity, pedestrians=peds,
                          progress_m=progress, driven_m=state.driven_m + moved,
                          out_of_corridor=state.out_of_corridor | (lateral > config.corridor_m),
                          reached_goal=state.reached_goal | (
                              jnp.sqrt(jnp.sum((target_pose[:2] - params.goal_xy) ** 2))
                              < config.goal_radius_m)
                          | (progress > config.arrival_completion * params.reference_length_m))
    return (state, contacts | hit, jnp.minimum(min_ped, ped_gap)), lateral


def step(params: EnvParams, state: EnvState, trajectory):
    """Advance one decision (0.5 s, `substeps` physics substeps) following `trajectory`.

    trajectory: (N, 3) timed trajectory, egocentric (x, y, yaw) metres / radians (waypoint i the
    pose i decisions ahead; `track_motion` executes its first decision). Returns (state, observation,
    reward_terms {"completion": route-completion increment, "collision": object/pedestrian/
    building contact flag, "deviation": road contact or corridor exit flag}, done, info).
    Once done, further steps leave the state unchanged and return zero rewards.
    """
    config = params.config
    safe, invalid = sanitize_trajectory(trajectory)
    motion = track_motion(safe, config.max_step_m, config.substeps)
    targets = jnp.concatenate([ego_to_world(state.pose, motion[:, :2]),
                               wrap_angle(state.pose[2] + motion[:, 2])[:, None]], -1)
    key, obs_key = jax.random.split(state.key)
    carry = (state.replace(key=key), jnp.zeros(len(CONTACT_KINDS), bool), jnp.array(jnp.inf))
    nearby = (nearest_objects(params.world, state.pose[:2], config.nearby_objects),
              *local_route(params, state.progress_m))
    (new, contacts, min_ped), lateral = jax.lax.scan(
        lambda c, p: _substep(params, nearby, c, p), carry, targets)
    close = min_ped < 0.5
    new = new.replace(t=state.t + 1, contact_steps=state.contact_steps + contacts.astype(jnp.int32),
                      close_steps=state.close_steps + close.astype(jnp.int32))
    new = new.replace(done=new.reached_goal | new.out_of_corridor | (new.t >= params.time_limit))
    # Freeze finished episodes: batched rollouts keep stepping until every episode is done.
    new = jax.tree.map(lambda a, b: jnp.where(state.done, a, b), state, new)
    live = ~state.done
    completion = (new.progress_m - state.progress_m) / params.reference_length_m
    rewards = {"completion": jnp.where(live, completion, 0.0),
               "collision": (live & jnp.any(contacts[:3])).astype(jnp.float32),
               "deviation": (live & (contacts[3] | (new.out_of_corridor & ~state.out_of_corridor))
                             ).astype(jnp.float32)}
    info = {"invalid_action": live & invalid, "contacts": live & contacts,
            "min_pedestrian_distance_m": jnp.where(live, min_ped, jnp.inf),
            "lateral_m": lateral[-1], "route_completion": new.progress_m / params.reference_length_m,
            "reached_goal": new.reached_goal, "out_of_corridor": new.out_of_corridor,
            "live": live}
    return new, _observe(params, new, obs_key), rewards, new.done, info


# ----------------------------------------------------------------------------- task generation (numpy)

def _pad(points: np.ndarray, length: int) -> np.ndarray:
    out = np.empty((length, 2), np.float32)
    out[: len(points)] = points
    out[len(points):] = points[-1]
    return out


def _fit(route: np.ndarray, epsilon: float, max_points: int) -> np.ndarray:
    """Douglas-Peucker simplification (cv2.approxPolyDP, open curve) to at most max_points."""
    while True:
        simple = cv2.approxPolyDP(route.astype(np.float32)[:, None, :], epsilon, False)[:, 0]
        if len(simple) <= max_points:
            return simple.astype(np.float64)
        epsilon *= 1.5


def app_route(reference: np.ndarray, rng: np.random.Generator, config: EnvConfig):
    """Nav-app route: simplified, per-segment lateral offsets and vertex jitter.

    reference (M, 2) world metres. A magnitude A ~ U(app_noise_m) is drawn per episode. The
    route is simplified by Douglas-Peucker (epsilon app_simplify_m); each segment is shifted
    sideways by A * U(0.35, 0.7), keeping the side of the previous segment with probability 0.7
    (map apps are consistently off to one side, e.g. on the road centreline); each vertex takes
    the mean shift of its segments plus a jitter of up to 0.3 A, so no vertex moves more than A
    from the simplified route. Returns ((R, 2) route, A).
    """
    coarse = _fit(reference, config.app_simplify_m, config.nav_route_points)
    magnitude = rng.uniform(*config.app_noise_m)
    d = np.diff(coarse, axis=0)
    normal = np.stack([-d[:, 1], d[:, 0]], -1) / np.linalg.norm(d, axis=1, keepdims=True)
    flips = rng.random(len(d)) < 0.3
    side = np.where(rng.random() < 0.5, 1.0, -1.0) * np.cumprod(np.where(flips, -1.0, 1.0))
    shift = normal * (side * magnitude * rng.uniform(0.35, 0.7, len(d)))[:, None]
    vertex_shift = np.zeros_like(coarse)
    counts = np.zeros(len(coarse))
    for offset in (0, 1):
        np.add.at(vertex_shift, np.arange(len(d)) + offset, shift)
        np.add.at(counts, np.arange(len(d)) + offset, 1)
    angle = rng.uniform(0, 2 * np.pi, len(coarse))
    radius = 0.3 * magnitude * np.sqrt(rng.uniform(0, 1, len(coarse)))
    jitter = radius[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1)
    return coarse + vertex_shift / counts[:, None] + jitter, magnitude


def _walkable_fn(world):
    semantic = np.asarray(world.semantic)
    origin = np.asarray(world.origin, np.float64)
    res = float(world.resolution)

    def is_walkable(xy):
        ij = np.floor((np.asarray(xy) - origin) / res).astype(int)
        h, w = semantic.shape
        inside = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        cls = semantic[np.clip(ij[:, 1], 0, h - 1), np.clip(ij[:, 0], 0, w - 1)]
        return inside & np.isin(cls, _WALKABLE)

    return is_walkable


def make_task_params(config: EnvConfig, world, start_pose, goal_xy, reference_route,
                     seed: int) -> EnvParams:
    """EnvParams for a given world and task (numpy; not batched). seed drives nav-route noise
    and pedestrians."""
    start_pose = geometry.check_pose(start_pose, "start_pose")
    reference = geometry.check_polyline(reference_route, "reference_route")
    reference = geometry.resample(reference, config.reference_step_m)
    if len(reference) > config.reference_points:
        raise ValueError(f"reference_route: expected at most {config.reference_points * config.reference_step_m}"
                         f" m, got {geometry.arc_length(reference)[-1]:.1f} m")
    arc = geometry.arc_length(reference)
    length = float(arc[-1])
    noise_rng = np.random.default_rng([seed, 2])
    if config.route_noise == "app":
        nav, magnitude = app_route(reference, noise_rng, config)
    else:
        nav, magnitude = _fit(reference, 0.05, config.nav_route_points), 0.0
    ped_rng = np.random.default_rng([seed, 3])
    count = int(ped_rng.integers(config.pedestrian_count[0], config.pedestrian_count[1] + 1)) \
        if config.task == "socialnav" else 0
    peds = peds_lib.spawn_along_route(ped_rng, reference, count, config.max_pedestrians,
                                      config.pedestrians, _walkable_fn(world), start_pose[:2])
    nominal_steps = length / (config.expert_speed_mps / config.decision_hz)
    time_limit = int(math.ceil(config.horizon_factor * nominal_steps)) + config.horizon_margin_steps
    paved = np.isin(np.asarray(world.semantic), _WALKABLE)
    clearance = scipy.ndimage.distance_transform_edt(paved) * float(world.resolution)
    arc_padded = np.full(config.reference_points, arc[-1], np.float32)
    arc_padded[: len(arc)] = arc
    return EnvParams(
        world=world, start_pose=start_pose.astype(np.float32),
        goal_xy=np.asarray(goal_xy, np.float32),
        reference_route=_pad(reference, config.reference_points), reference_arc=arc_padded,
        reference_length_m=np.float32(length),
        nav_route=_pad(nav, config.nav_route_points), nav_route_len=np.int32(len(nav)),
        nav_noise_m=np.float32(magnitude), pedestrians=peds, time_limit=np.int32(time_limit),
        edge_clearance=np.minimum(np.round(clearance * 10.0), 255).astype(np.uint8),
        gnss_noise_std=np.array([config.gnss_noise_m, config.gnss_noise_m, config.gnss_yaw_noise_rad],
                                np.float32), seed=np.uint32(seed), config=config)


def make_episode(config: EnvConfig, seed: int) -> EnvParams:
    """One episode's EnvParams from a seed (numpy, outside jit). Same seed -> same episode."""
    if config.split == "c_turn":
        world, _, start_pose, goal_xy, reference = world_lib.make_scenario("c_turn")
    else:
        world, info = world_lib.generate_world(seed, config.split, config.world)
        start_pose, goal_xy, reference = world_lib.sample_task(
            world, info, np.random.default_rng([seed, 1]))
    return make_task_params(config, world, start_pose, goal_xy, reference, seed)


def stack(episodes: Sequence[EnvParams]) -> EnvParams:
    """Batch episodes along a new leading axis (numpy)."""
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *episodes)


def make_params(config: EnvConfig, seeds: Sequence[int]) -> EnvParams:
    """Batched EnvParams (leading axis len(seeds)) for the given episode seeds."""
    if len(seeds) == 0:
        raise ValueError("seeds: expected at least one episode seed, got none")
    return stack([make_episode(config, int(s)) for s in seeds])


batch_reset = jax.jit(jax.vmap(reset))
batch_step = jax.jit(jax.vmap(step))
