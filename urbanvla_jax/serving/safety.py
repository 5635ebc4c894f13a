"""The robot loop's checks on what it is about to execute, and its tick schedule (pure functions).

Trajectories are (N, 3) egocentric waypoints: x forward, y left (metres), yaw (radians).
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from urbanvla_jax import geometry


@dataclasses.dataclass(frozen=True)
class TrajectoryLimits:
    """What a served trajectory may hold before the robot refuses it.

    max_backward_m: how far behind the robot (x < 0) a waypoint may lie; a sidewalk robot that
      backs up needs an operator.
    max_reach_m: how far from the robot (|x|, |y|) any waypoint may lie (the policy's
      trajectories span about 4 m at walking speed; this catches units and scaling errors).
    max_yaw_rad: largest |yaw| of a waypoint (a heading is an angle in [-pi, pi]).
    """
    max_backward_m: float = 0.5
    max_reach_m: float = 20.0
    max_yaw_rad: float = math.pi


MAX_REVERSE_M = 1.0      # most metres a drive's commands may back the robot up, in all
STAND_STILL_M = 0.05     # waypoint 1 nearer than this: the controller turns in place or stands still


def trajectory_problem(trajectory, num_waypoints: int, limits: TrajectoryLimits = TrajectoryLimits()) -> str | None:
    """Why ``trajectory`` must not be executed (its shape, a non-finite value, a waypoint out of
    ``limits``, naming the first offending waypoint), or None when it may."""
    array = np.asarray(trajectory)
    if array.shape != (num_waypoints, 3) or array.dtype.kind != "f":
        return f"trajectory: expected ({num_waypoints}, 3) floats, got {array.shape} {array.dtype}"
    bad = ~np.isfinite(array).all(axis=1)
    if bad.any():
        return f"trajectory: waypoint {int(np.argmax(bad))} is not finite ({array[np.argmax(bad)].tolist()})"
    checks = ((array[:, 0] < -limits.max_backward_m, f"lies behind the robot (x < -{limits.max_backward_m} m)"),
              (np.abs(array[:, :2]).max(axis=1) > limits.max_reach_m, f"lies beyond {limits.max_reach_m} m"),
              (np.abs(array[:, 2]) > limits.max_yaw_rad, f"has |yaw| > {limits.max_yaw_rad:.4f} rad"))
    for failed, what in checks:
        if failed.any():
            k = int(np.argmax(failed))
            return f"trajectory: waypoint {k} {np.round(array[k], 3).tolist()} {what}"
    return None


def _arc_to_waypoint_1(trajectory: np.ndarray) -> tuple[float, float] | None:
    """(curvature 1/m, signed arc length m, negative backwards) of the tracking controller's arc
    to waypoint 1 (``sim.env.track_motion``), or None within ``STAND_STILL_M`` of the robot."""
    x, y = float(trajectory[0, 0]), float(trajectory[0, 1])
    d_sq = x * x + y * y
    if d_sq < STAND_STILL_M**2:
        return None
    k = float(np.clip(2.0 * y / d_sq, -geometry.MAX_CURVATURE, geometry.MAX_CURVATURE))
    k = k if abs(k) >= 1e-6 else 1e-6
    return k, float(np.arctan2(k * x, 1.0 - k * y) / k)


def reverse_m(trajectory: np.ndarray) -> float:
    """Metres the tracking controller backs the robot up to reach waypoint 1 of an (N, 3)
    egocentric trajectory (0 when it drives forwards, turns in place or stands still)."""
    arc = _arc_to_waypoint_1(np.asarray(trajectory, np.float64))
    return 0.0 if arc is None else max(-arc[1], 0.0)


def clip_trajectory(trajectory: np.ndarray, max_step_m: float) -> np.ndarray:
    """(N, 3) egocentric timed trajectory whose next decision's motion is at most ``max_step_m``
    metres: waypoint 1 (where the robot is to be one decision from now, the part the tracking
    controller executes, ``sim.env.track_motion``) moves back along the controller's arc to that
    arc length, facing along it; later waypoints (where it is to be afterwards) are as they were."""
    out = np.array(trajectory, np.float64)
    arc = _arc_to_waypoint_1(out)
    if arc is None:
        return out.astype(np.float32)
    k, arc_m = arc
    if abs(arc_m) > max_step_m:
        theta = k * np.copysign(max_step_m, arc_m)
        out[0] = [np.sin(theta) / k, (1.0 - np.cos(theta)) / k, theta]
    return out.astype(np.float32)


def next_tick(scheduled: float, now: float, period_s: float) -> tuple[float, int]:
    """(the next tick after ``scheduled`` that is not yet past at ``now``, how many ticks were
    missed): after a stall the loop skips the ticks it missed instead of running them in a burst."""
    following = scheduled + period_s
    if following >= now:
        return following, 0
    missed = math.ceil((now - following) / period_s)
    return following + missed * period_s, missed
