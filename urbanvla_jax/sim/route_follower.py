"""The blind baseline: pure pursuit along the nav-app route from the GNSS pose, no cameras.

It is the reference every learned policy must beat on nav-app routes (it follows the route's
offset wherever it goes), and the drifting behaviour of `data.collect`'s `drifting_expert`.
Pure JAX; vmap over episodes.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from urbanvla_jax.sim import env as env_lib


def route_follower_trajectory(gnss_pose, nav_route, nav_route_len, *, lookahead_m: float = 3.0,
                              step_m: float = 1.5, num_waypoints: int = 8):
    """Blind pure pursuit along the nav-app route: (N, 3) egocentric timed trajectory for one episode.

    gnss_pose (3,) world pose as the policy sees it; nav_route (R, 2) world metres, nav_route_len
    () valid points. The carrot is lookahead_m past the closest route point; the trajectory is
    the pure-pursuit arc (curvature 2 y / d^2 to the carrot) over min(step_m, distance to end)
    in the next decision, straight on after it (``env.timed_arc``).
    """
    r = nav_route.shape[0]
    valid_seg = jnp.arange(r - 1) < nav_route_len - 1
    seg = jnp.sqrt(jnp.sum(jnp.diff(nav_route, axis=0) ** 2, -1)) * valid_seg
    arc = jnp.concatenate([jnp.zeros(1), jnp.cumsum(seg)])
    along, dist = env_lib.project_on_route(nav_route, arc, gnss_pose[:2])
    s = along[jnp.argmin(jnp.where(valid_seg, dist, jnp.inf))]
    total = arc[-1]
    target_s = jnp.minimum(s + lookahead_m, total)
    # arc is flat over padding, so interpolate on the strictly increasing valid prefix.
    target = jnp.stack([jnp.interp(target_s, arc, nav_route[:, 0]),
                        jnp.interp(target_s, arc, nav_route[:, 1])])
    local = env_lib.world_to_ego(gnss_pose, target)
    d_sq = jnp.maximum(jnp.sum(local**2), 1e-6)
    curvature = 2.0 * local[1] / d_sq
    return env_lib.timed_arc(curvature, jnp.minimum(step_m, jnp.maximum(total - s, 0.0)), num_waypoints)


class RouteFollower:
    """Batched blind pure pursuit behind the `policy.Policy` protocol."""

    def __init__(self, num_waypoints: int = 8):
        self._plan = jax.jit(jax.vmap(lambda p, r, n: route_follower_trajectory(
            p, r, n, num_waypoints=num_waypoints)))

    def reset(self, batch_size: int) -> None:
        del batch_size

    def __call__(self, observation: env_lib.Observation) -> jax.Array:
        return self._plan(observation.gnss_pose, observation.nav_route, observation.nav_route_len)
