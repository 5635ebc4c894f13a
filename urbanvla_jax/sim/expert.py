"""Privileged expert: reference-route following with a local planner over a fan of arcs.

The global path is the episode's reference route (world.plan_route: shortest, centreline-biased
walkable path). Each decision the local planner scores a fan of constant-curvature arcs
(curvature x speed, a few short reversing arcs and turn-in-place options) over a 1 s look-ahead (two decisions at the
same curvature) by: progress towards a carrot 4 m further along the route, lateral offset from
the route, clearance of the 1.5 m x 1.0 m footprint from objects, from pedestrians at their
constant-velocity predicted positions, and from building / road cells of the raster. The
first decision's part of the best arc is returned as a timed trajectory (``env.timed_arc``: that
arc now, straight on after it; turning in place or backing up, then standing): (N, 3) egocentric
(x forward, y left, yaw) metres / radians, waypoint i the pose i decisions ahead. Only waypoint 1
is executed (``env.track_motion`` drives exactly the chosen arc); what the expert does after is
what its next decisions choose, which is what collected labels record. Pure JAX; vmap over
episodes.
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.sim import env as env_lib


@dataclasses.dataclass(frozen=True)
class ExpertConfig:
    """Planner weights; lengths metres, times seconds."""

    curvatures: tuple[float, ...] = tuple(np.linspace(-1.2, 1.2, 17).tolist())
    step_lengths: tuple[float, ...] = (1.5, 1.1, 0.7, 0.3)
    spins_rad: tuple[float, ...] = (-1.2, -0.6, 0.6, 1.2)
    reverse_curvatures: tuple[float, ...] = (-0.8, 0.0, 0.8)
    reverse_m: float = 0.6
    samples: int = 8
    nearest_objects: int = 24
    lookahead_m: float = 4.0
    object_margin_m: float = 0.35
    pedestrian_margin_m: float = 0.7
    personal_space_m: float = 0.5
    w_progress: float = 1.0
    w_lateral: float = 1.0
    lateral_free_m: float = 1.0         # offsets from the route up to this are free
    edge_margin_m: float = 0.9          # wanted clearance of the pose from non-paved cells
    w_edge: float = 6.0
    w_heading: float = 0.3
    w_clearance: float = 8.0
    contact_cost: float = 100.0
    road_cost: float = 30.0
    personal_space_cost: float = 4.0
    reverse_cost: float = 8.0           # backing up and turning in place are escapes only
    spin_cost: float = 3.0


def _candidates(config: ExpertConfig, num_waypoints: int, decision_s: float):
    """(Q, S, 3) look-ahead samples over two decisions, (Q, N, 3) timed trajectories that drive
    each candidate's first decision, (S,) sample times in seconds."""
    curv, length = np.meshgrid(np.asarray(config.curvatures), np.asarray(config.step_lengths),
                               indexing="ij")
    curv, length = curv.ravel(), length.ravel()
    frac = jnp.arange(1, config.samples + 1) / config.samples
    look = jax.vmap(lambda k, d: env_lib.arc_poses(k, 2 * d * frac))(curv, length)
    first = jax.vmap(lambda k, d: env_lib.timed_arc(k, d, num_waypoints))(curv, length)
    back = np.asarray(config.reverse_curvatures)
    back_look = jax.vmap(lambda k: env_lib.arc_poses(k, -config.reverse_m * frac))(back)
    back_first = jax.vmap(lambda k: env_lib.timed_arc(k, -config.reverse_m, num_waypoints))(back)
    spins = np.asarray(config.spins_rad)
    spin_look = jnp.zeros((len(spins), config.samples, 3)).at[:, :, 2].set(spins[:, None] * frac)
    spin_first = jnp.zeros((len(spins), num_waypoints, 3)).at[:, :, 2].set(spins[:, None])
    return (jnp.concatenate([look, back_look, spin_look]),
            jnp.concatenate([first, back_first, spin_first]), 2.0 * decision_s * frac)


def plan(params: env_lib.EnvParams, privileged: env_lib.Privileged,
         config: ExpertConfig = ExpertConfig(), num_waypoints: int = 8) -> jax.Array:
    """Expert timed trajectory (N, 3) egocentric for one episode from privileged state."""
    env_config = params.config
    half = jnp.asarray(env_config.footprint_m, jnp.float32) / 2
    pose = privileged.pose
    look, first, times = _candidates(config, num_waypoints, 1.0 / env_config.decision_hz)
    q, s = look.shape[:2]
    world_xy = env_lib.ego_to_world(pose, look[..., :2])                        # (Q, S, 2)
    world_yaw = pose[2] + look[..., 2]
    poses = jnp.concatenate([world_xy, world_yaw[..., None]], -1).reshape(-1, 3)

    length = params.reference_length_m
    carrot_s = jnp.minimum(privileged.progress_m + config.lookahead_m, length)
    carrot = jnp.stack([jnp.interp(carrot_s, params.reference_arc, params.reference_route[:, 0]),
                        jnp.interp(carrot_s, params.reference_arc, params.reference_route[:, 1])])
    end = world_xy[:, -1]
    progress_cost = jnp.sqrt(jnp.sum((end - carrot) ** 2, -1))
    to_carrot = carrot - end
    heading_err = env_lib.wrap_angle(jnp.arctan2(to_carrot[:, 1], to_carrot[:, 0]) - world_yaw[:, -1])
    near_goal = jnp.sqrt(jnp.sum((end - carrot) ** 2, -1)) < 1.0
    heading_cost = jnp.where(near_goal, 0.0, jnp.abs(heading_err))

    route, arc = env_lib.local_route(params, privileged.progress_m)
    lateral = jax.vmap(lambda xy: jnp.min(env_lib.project_on_route(route, arc, xy)[1]))(end)
    lateral = jnp.maximum(lateral - config.lateral_free_m, 0.0)
    edge = env_lib.edge_clearance_at(params, world_xy)                          # (Q, S)

    # Only the objects nearest the agent can be reached within the 3 m look-ahead.
    near_world = env_lib.nearest_objects(params.world, pose[:2], config.nearest_objects)
    obj = jax.vmap(lambda p: jnp.min(env_lib.object_gaps(near_world, p, half), initial=jnp.inf))(poses)
    obj = obj.reshape(q, s)
    ped_future = privileged.ped_xy[None] + privileged.ped_velocity[None] * times[:, None, None]  # (S, P, 2)
    ped = jax.vmap(lambda p, xy: jnp.min(jnp.where(
        privileged.ped_valid, env_lib.footprint_disc_distance(p, half, xy, env_config.pedestrians.radius),
        jnp.inf), initial=jnp.inf))(poses, jnp.tile(ped_future, (q, 1, 1)))
    ped = ped.reshape(q, s)
    building, road = jax.vmap(lambda p: env_lib.raster_contacts(params.world, p, half))(poses)
    building, road = building.reshape(q, s), road.reshape(q, s)

    # Nearer samples matter more: the second decision can still change course.
    discount = jnp.linspace(1.0, 0.5, s)

    def barrier(gap, margin):
        contact = jnp.where(gap < 0.0, config.contact_cost + 50.0 * -gap, 0.0)
        soft = config.w_clearance * jnp.square(jnp.clip(margin - gap, 0.0, margin))
        return jnp.max((contact + soft) * discount, -1)

    safety = (barrier(obj, config.object_margin_m) + barrier(ped, config.pedestrian_margin_m)
              + jnp.max(jnp.where(ped < config.personal_space_m, config.personal_space_cost, 0.0)
                        * discount, -1)
              + jnp.max(building * config.contact_cost * discount, -1)
              + jnp.max(road * config.road_cost * discount, -1)
              + jnp.max(config.w_edge * jnp.square(jnp.clip(config.edge_margin_m - edge, 0.0, None))
                        * discount, -1))
    n_fwd = len(config.curvatures) * len(config.step_lengths)
    n_back = len(config.reverse_curvatures)
    kind_cost = jnp.concatenate([jnp.zeros(n_fwd), jnp.full(n_back, config.reverse_cost),
                                 jnp.full(len(config.spins_rad), config.spin_cost)])
    cost = (config.w_progress * progress_cost + config.w_lateral * lateral
            + config.w_heading * heading_cost + safety + kind_cost)
    return first[jnp.argmin(cost)]


def continuation(params: env_lib.EnvParams, state: env_lib.EnvState, config: ExpertConfig = ExpertConfig(),
                 num_waypoints: int = 8) -> jax.Array:
    """World poses (N, 3) of the expert driving on from ``state`` for N decisions: the label of a
    step whatever drove into it (a branch of the episode: the same pedestrians, no perturbation,
    physics only, no rendering; the episode's time limit does not cut it). A finished episode
    (goal reached, corridor left) stands where it ended. For an episode the expert itself drives,
    this is its recorded future."""
    quiet = params.replace(config=dataclasses.replace(params.config, render=False),
                           time_limit=jnp.asarray(np.iinfo(np.int32).max, jnp.int32))

    def decide(s: env_lib.EnvState, _):
        peds = s.pedestrians
        seen = env_lib.Privileged(pose=s.pose, progress_m=s.progress_m, ped_xy=peds.xy,
                                  ped_velocity=peds.velocity, ped_valid=peds.valid)
        after = env_lib.step(quiet, s, plan(quiet, seen, config, num_waypoints=1))[0]
        return after, after.pose

    return jax.lax.scan(decide, state, None, length=num_waypoints)[1]


class ExpertPolicy:
    """Batched privileged expert behind the `policy.Policy` protocol (needs `bind(params)`).
    ``expert_plan`` is its last plan (B, N, 3) numpy, as for the behaviours built on it."""

    def __init__(self, config: ExpertConfig = ExpertConfig(), num_waypoints: int = 8):
        self.config = config
        self.num_waypoints = num_waypoints
        self._params = None
        self._plan = jax.jit(jax.vmap(lambda p, o: plan(p, o, config, num_waypoints)))
        self._continue = jax.jit(jax.vmap(lambda p, s: continuation(p, s, config, num_waypoints)))
        self.expert_plan: np.ndarray | None = None

    def bind(self, params: env_lib.EnvParams) -> None:
        """Give the expert the batch's privileged task (world, reference route)."""
        self._params = params

    def reset(self, batch_size: int) -> None:
        del batch_size

    def continuations(self, params: env_lib.EnvParams, state: env_lib.EnvState) -> np.ndarray:
        """(B, N, 3) world poses of ``continuation`` for a batch (params, state)."""
        return np.asarray(self._continue(params, state), np.float32)

    def __call__(self, observation: env_lib.Observation) -> np.ndarray:
        if self._params is None:
            raise ValueError("ExpertPolicy: call bind(params) with the batch's EnvParams first")
        self.expert_plan = np.asarray(self._plan(self._params, observation.privileged), np.float32)
        return self.expert_plan


def perturb_plan(plan: np.ndarray, rng: np.random.Generator, *, prob: float, lateral_m: float,
                 yaw_rad: float) -> np.ndarray:
    """A swerved copy of an expert timed trajectory (N, 3), with probability `prob`: a lateral
    offset (std `lateral_m` metres at waypoint 1, the executed one) and a heading error (std
    `yaw_rad` radians), both growing by as much again with every later waypoint (decision); else
    `plan` itself. A plan that turns in place or stands (waypoint 1 within 5 cm) is not swerved."""
    if rng.random() >= prob or np.hypot(plan[0, 0], plan[0, 1]) < 0.05:
        return plan
    ramp = np.arange(1, len(plan) + 1)
    out = plan.copy()
    out[:, 1] += rng.normal(0.0, lateral_m) * ramp
    out[:, 2] += rng.normal(0.0, yaw_rad) * ramp
    return out


class NoisyExpertPolicy:
    """The expert's plans, swerved by `perturb_plan` (DART-style; the `policy.PrivilegedPolicy`
    protocol). ``expert_plan`` is the clean plan of the last decision.

    Each episode has its own generator, seeded by `seed` and the episode's seed (``bind``), so an
    episode swerves the same whatever batch it runs in. ``expert``: the expert to swerve (one
    shared instance keeps its compiled planner), by default a new one of ``config``."""

    def __init__(self, config: ExpertConfig = ExpertConfig(), num_waypoints: int = 8, *, prob: float = 0.3,
                 lateral_m: float = 0.6, yaw_rad: float = 0.3, seed: int = 0, expert: ExpertPolicy | None = None):
        self.expert = expert or ExpertPolicy(config, num_waypoints)
        self.prob, self.lateral_m, self.yaw_rad, self.seed = prob, lateral_m, yaw_rad, seed
        self._rngs: list[np.random.Generator] = []
        self.expert_plan: np.ndarray | None = None

    def bind(self, params: env_lib.EnvParams) -> None:
        self.expert.bind(params)
        self._rngs = [np.random.default_rng([self.seed, int(s), 7]) for s in np.asarray(params.seed)]

    def reset(self, batch_size: int) -> None:
        del batch_size

    def __call__(self, observation: env_lib.Observation) -> np.ndarray:
        self.expert_plan = self.expert(observation)
        if len(self._rngs) != len(self.expert_plan):
            raise ValueError(f"NoisyExpertPolicy: call bind(params) for a batch of {len(self.expert_plan)} first")
        return np.stack([perturb_plan(p, r, prob=self.prob, lateral_m=self.lateral_m, yaw_rad=self.yaw_rad)
                         for p, r in zip(self.expert_plan, self._rngs)]).astype(np.float32)


def next_drifting(drifting: np.ndarray, lateral_m: np.ndarray, rng: np.random.Generator, *, prob: float,
                  mean_steps: float, max_m: float) -> np.ndarray:
    """Which episodes drift next decision (B,) bool, from this decision's `drifting` (B,) bool and
    the agent's distance from the reference route `lateral_m` (B,) metres: a drift ends after a
    geometric number of decisions (mean `mean_steps`) or at `max_m`; an expert stretch turns into
    a drift with probability `prob` per decision."""
    u = rng.random(drifting.shape)
    stop = (u < 1.0 / mean_steps) | (lateral_m >= max_m)
    return np.where(drifting, ~stop, u < prob)


class DriftingExpertPolicy:
    """The expert, handing the wheel for random stretches of decisions to a blind ``follower``
    (the route follower: it drifts along the nav-app route's offset as a policy that trusts the
    roadbook does); ``expert_plan`` is the expert's plan back to the reference route. Drifts start
    with probability `prob` per decision and end as `next_drifting` says (``observe`` reads the
    agent's distance from the route after each decision); a batch's drifts are seeded by `seed`
    and its first episode's seed."""

    def __init__(self, expert: ExpertPolicy, follower, *, prob: float, mean_steps: float, max_m: float,
                 seed: int = 0):
        self.expert, self.follower = expert, follower
        self.prob, self.mean_steps, self.max_m, self.seed = prob, mean_steps, max_m, seed
        self.drifting = np.zeros((0,), bool)
        self._rng = np.random.default_rng()
        self.expert_plan: np.ndarray | None = None

    def bind(self, params: env_lib.EnvParams) -> None:
        self.expert.bind(params)
        seeds = np.asarray(params.seed)
        self._rng = np.random.default_rng([self.seed, int(seeds[0]), 11])
        self.drifting = np.zeros(len(seeds), bool)

    def reset(self, batch_size: int) -> None:
        self.follower.reset(batch_size)

    def __call__(self, observation: env_lib.Observation) -> np.ndarray:
        self.expert_plan = self.expert(observation)
        if not self.drifting.any():
            return self.expert_plan
        followed = np.asarray(self.follower(observation), np.float32)
        return np.where(self.drifting[:, None, None], followed, self.expert_plan)

    def observe(self, info: dict) -> None:
        """After a decision: who drifts next, from ``info["lateral_m"]`` (B,) metres."""
        self.drifting = next_drifting(self.drifting, np.asarray(info["lateral_m"]), self._rng, prob=self.prob,
                                      mean_steps=self.mean_steps, max_m=self.max_m)
