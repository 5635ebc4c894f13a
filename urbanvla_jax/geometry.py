"""SE(2) poses, frame changes and polyline operations shared by route, sim and data code.

Frames: the world frame is ENU (x east, y north, metres); a pose is
``(x, y, yaw)`` with yaw counter-clockwise from the world x axis, radians in
(-pi, pi]. A point's egocentric coordinates in a pose's frame have x forward and
y left. Polylines are (M, 2) float arrays of world points in metres, visited in
order; the arc position of a point on a polyline is the path length from the
polyline's first vertex, metres.

Everything is vectorised numpy; leading batch dimensions broadcast where stated.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

# Row chunk for pairwise segment tests: bounds memory to about
# _CHUNK * M * 2 bytes per temporary array for long polylines.
_CHUNK = 256

# Sharpest arc (1/m) the tracking controller drives (``sim.env.track_motion``; the robot side's
# ``serving.safety.clip_trajectory`` follows the same arc): the expert's sharpest, 0.83 m radius.
MAX_CURVATURE = 1.2


def wrap_angle(angle) -> np.ndarray:
    """Wraps angles to (-pi, pi].

    Args:
      angle: any shape, radians.
    Returns:
      Same shape, radians in (-pi, pi] (pi stays pi, -pi becomes pi).
    """
    angle = np.asarray(angle, dtype=np.float64)
    return np.pi - np.mod(np.pi - angle, 2.0 * np.pi)


def rotation(yaw) -> np.ndarray:
    """Rotation matrices for yaws.

    Args:
      yaw: (...) radians.
    Returns:
      (..., 2, 2) matrices mapping frame vectors to world vectors.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def check_pose(pose, name: str = "pose") -> np.ndarray:
    """Validates one pose.

    Args:
      pose: (3,) ``[x, y, yaw]`` metres, metres, radians.
      name: argument name used in error messages.
    Returns:
      (3,) float64 copy.
    Raises:
      ValueError: wrong shape or non-finite values.
    """
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape != (3,):
        raise ValueError(f"{name} must have shape (3,) [x, y, yaw], got shape {pose.shape}")
    if not np.all(np.isfinite(pose)):
        raise ValueError(f"{name} must be finite, got {pose.tolist()}")
    return pose


def distinct_points(xy) -> np.ndarray:
    """A polyline without its points that coincide with the point kept before them.

    A point coincides with the one before when the segment between them does not
    move the arc position on (``arc_length``: equal points, or points closer than
    the float64 resolution of the arc position there) or its length squared is 0
    in float64 (``project`` divides by it).

    Args:
      xy: (M, 2) finite metres, M >= 1.
    Returns:
      (M', 2) float64, 1 <= M' <= M, the first point kept: every segment's
      length and its square are positive and arc positions strictly increase.
    """
    xy = np.asarray(xy, dtype=np.float64)
    while True:
        step = np.diff(arc_length(xy))
        moved = step * step > 0
        if moved.all():
            return xy
        xy = xy[np.concatenate([[True], moved])]


def check_polyline(xy, name: str = "route_xy") -> np.ndarray:
    """Validates a polyline and drops consecutive points that coincide (``distinct_points``).

    Args:
      xy: (M, 2) metres.
      name: argument name used in error messages.
    Returns:
      (M', 2) float64 with no two coinciding consecutive points, M' >= 2, so
      every segment has positive length and arc positions strictly increase.
    Raises:
      ValueError: wrong shape, empty, NaN/inf coordinates, or fewer than two
        distinct points.
    """
    xy = np.asarray(xy, dtype=np.float64)
    if xy.ndim != 2 or xy.shape[-1] != 2:
        raise ValueError(f"{name} must have shape (M, 2), got shape {xy.shape}")
    if xy.shape[0] == 0:
        raise ValueError(f"{name} is empty; expected at least 2 distinct points")
    if not np.isfinite(xy).all():
        bad = np.flatnonzero(~np.isfinite(xy).all(axis=1))
        raise ValueError(f"{name} has non-finite (NaN/inf) coordinates at rows {bad[:10].tolist()}")
    xy = distinct_points(xy)
    if len(xy) < 2:
        raise ValueError(
            f"{name} must have at least 2 distinct points, got {len(xy)} after dropping duplicates"
        )
    return xy


def compose(a, b) -> np.ndarray:
    """Composes poses: ``b`` expressed in frame ``a`` -> ``b`` in ``a``'s parent frame.

    Args:
      a, b: (..., 3) poses [x, y, yaw]; leading dimensions broadcast.
    Returns:
      (..., 3) pose, yaw wrapped.
    """
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    c, s = np.cos(a[..., 2]), np.sin(a[..., 2])
    x = a[..., 0] + c * b[..., 0] - s * b[..., 1]
    y = a[..., 1] + s * b[..., 0] + c * b[..., 1]
    return np.stack([x, y, wrap_angle(a[..., 2] + b[..., 2])], -1)


def invert(pose) -> np.ndarray:
    """Inverse pose: ``compose(invert(p), p)`` is the identity.

    Args:
      pose: (..., 3) [x, y, yaw].
    Returns:
      (..., 3) pose, yaw wrapped.
    """
    pose = np.asarray(pose, np.float64)
    c, s = np.cos(pose[..., 2]), np.sin(pose[..., 2])
    x = -(c * pose[..., 0] + s * pose[..., 1])
    y = s * pose[..., 0] - c * pose[..., 1]
    return np.stack([x, y, wrap_angle(-pose[..., 2])], -1)


def world_to_ego_points(points, pose) -> np.ndarray:
    """World points -> egocentric coordinates in ``pose``'s frame (x forward, y left).

    Args:
      points: (..., N, 2) world metres.
      pose: (..., 3) world pose; its leading dimensions broadcast with points'.
    Returns:
      (..., N, 2) egocentric metres.
    """
    points, pose = np.asarray(points, np.float64), np.asarray(pose, np.float64)
    d = points - pose[..., None, :2]
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def ego_to_world_points(points, pose) -> np.ndarray:
    """Egocentric points in ``pose``'s frame -> world coordinates.

    Args:
      points: (..., N, 2) egocentric metres.
      pose: (..., 3) world pose.
    Returns:
      (..., N, 2) world metres.
    """
    points, pose = np.asarray(points, np.float64), np.asarray(pose, np.float64)
    c, s = np.cos(pose[..., 2])[..., None], np.sin(pose[..., 2])[..., None]
    x = pose[..., None, 0] + c * points[..., 0] - s * points[..., 1]
    y = pose[..., None, 1] + s * points[..., 0] + c * points[..., 1]
    return np.stack([x, y], -1)


def world_to_ego_poses(poses, pose) -> np.ndarray:
    """World poses -> poses relative to ``pose`` (its egocentric frame).

    Args:
      poses: (..., N, 3) world poses.
      pose: (..., 3) reference world pose.
    Returns:
      (..., N, 3) egocentric poses, yaw wrapped.
    """
    return compose(invert(pose)[..., None, :], poses)


def ego_to_world_poses(poses, pose) -> np.ndarray:
    """Egocentric poses relative to ``pose`` -> world poses.

    Args:
      poses: (..., N, 3) egocentric poses.
      pose: (..., 3) reference world pose.
    Returns:
      (..., N, 3) world poses, yaw wrapped.
    """
    return compose(np.asarray(pose, np.float64)[..., None, :], poses)


def arc_length(xy) -> np.ndarray:
    """Cumulative arc length at each vertex.

    Args:
      xy: (M, 2) metres.
    Returns:
      (M,) metres, starting at 0.
    """
    xy = np.asarray(xy, np.float64)
    seg = np.hypot(*np.diff(xy, axis=0).T)
    return np.concatenate([[0.0], np.cumsum(seg)])


def interpolate(xy, s, arc=None) -> np.ndarray:
    """Points at arc positions along a polyline, clamped to its ends.

    Args:
      xy: (M, 2) metres, no duplicate consecutive points (``check_polyline``).
      s: (...) arc positions, metres; values outside [0, length] give the end points.
      arc: optional (M,) precomputed ``arc_length(xy)``.
    Returns:
      (..., 2) metres.
    """
    xy = np.asarray(xy, np.float64)
    arc = arc_length(xy) if arc is None else arc
    s = np.asarray(s, np.float64)
    return np.stack([np.interp(s, arc, xy[:, 0]), np.interp(s, arc, xy[:, 1])], -1)


def resample_arcs(length_m: float, step_m: float, *, include_end: bool = True) -> np.ndarray:
    """Arc positions 0, step_m, 2 step_m, ... <= length_m (and length_m itself with include_end).

    Args:
      length_m: polyline length, metres.
      step_m: spacing, metres, > 0.
      include_end: append ``length_m`` unless the last sample already is it.
    Returns:
      (K,) metres, increasing.
    Raises:
      ValueError: step_m not positive and finite.
    """
    if not (np.isfinite(step_m) and step_m > 0):
        raise ValueError(f"step_m must be positive and finite, got {step_m}")
    s = np.arange(int(np.floor(length_m / step_m + 1e-9)) + 1) * step_m
    if include_end and length_m - s[-1] > 1e-9 * max(1.0, length_m):
        s = np.append(s, length_m)
    return s


def resample(xy, step_m: float, *, include_end: bool = True) -> np.ndarray:
    """Resamples a polyline at a fixed arc-length step.

    Point i lies at arc position ``i * step_m`` on the input polyline (so it
    cuts no corners between samples). With ``include_end`` the last vertex is
    appended unless the last sample already coincides with it.

    Args:
      xy: (M, 2) metres, no duplicate consecutive points.
      step_m: spacing, metres, > 0.
      include_end: append the polyline's end point.
    Returns:
      (K, 2) metres, K = floor(length / step_m) + 1 (+1 for the end point).
    Raises:
      ValueError: step_m not positive and finite.
    """
    arc = arc_length(xy)
    return interpolate(xy, resample_arcs(arc[-1], step_m, include_end=include_end), arc)


def heading(xy) -> np.ndarray:
    """Tangent direction at each vertex of a polyline, by central differences.

    Uses ``np.gradient`` (one-sided at the ends): at an interior vertex the
    heading is the direction from the previous to the next vertex, so a sharp
    corner between equal-length segments gets the bisecting direction.

    Args:
      xy: (M, 2) metres, M >= 2.
    Returns:
      (M,) radians in (-pi, pi].
    """
    d = np.gradient(np.asarray(xy, np.float64), axis=0)
    return wrap_angle(np.arctan2(d[:, 1], d[:, 0]))


class Projection(NamedTuple):
    """Closest points of query points on a polyline.

    Fields (leading shape ``...`` of the query points):
      arc_m: (...) arc position of the closest point, metres.
      lateral_m: (...) signed distance, positive when the point is left of the
        route direction, metres.
      closest: (..., 2) closest point on the polyline, metres.
      segment: (...) int index i of the closest segment (vertices i, i+1).
    """

    arc_m: np.ndarray
    lateral_m: np.ndarray
    closest: np.ndarray
    segment: np.ndarray


def project(xy, points, arc=None) -> Projection:
    """Projects points onto a polyline (globally closest point).

    Args:
      xy: (M, 2) metres, no duplicate consecutive points.
      points: (..., 2) metres.
      arc: optional (M,) precomputed ``arc_length(xy)``.
    Returns:
      ``Projection`` with leading shape ``...``. Ties go to the earliest segment.
    """
    xy = np.asarray(xy, np.float64)
    points = np.asarray(points, np.float64)
    arc = arc_length(xy) if arc is None else arc
    a, d = xy[:-1], xy[1:] - xy[:-1]
    seg_len = arc[1:] - arc[:-1]
    lead = points.shape[:-1]
    flat = points.reshape(-1, 1, 2)
    rel = flat - a                                                   # (P, S, 2)
    t = np.clip((rel * d).sum(-1) / (seg_len * seg_len), 0.0, 1.0)  # (P, S)
    off = rel - t[..., None] * d
    dist2 = (off * off).sum(-1)
    seg = dist2.argmin(1)
    rows = np.arange(len(flat))
    t_best, rel_best, d_best = t[rows, seg], rel[rows, seg], d[seg]
    cross = d_best[:, 0] * rel_best[:, 1] - d_best[:, 1] * rel_best[:, 0]
    lateral = np.copysign(np.sqrt(dist2[rows, seg]), np.where(cross < 0, -1.0, 1.0))
    return Projection(
        arc_m=(arc[seg] + t_best * seg_len[seg]).reshape(lead),
        lateral_m=lateral.reshape(lead),
        closest=(a[seg] + t_best[:, None] * d_best).reshape(lead + (2,)),
        segment=seg.reshape(lead),
    )


def self_intersects(xy) -> bool:
    """Whether a polyline crosses or touches itself.

    Two segments that are not neighbours (sharing a vertex) must not meet: a
    proper crossing, a vertex lying on another segment and a path returning to
    an earlier vertex all count.

    Args:
      xy: (M, 2) metres, no duplicate consecutive points.
    Returns:
      True if the path meets itself.
    """
    xy = np.asarray(xy, np.float64)
    p, q = xy[:-1], xy[1:]
    n = len(p)
    if n < 3:
        return False
    # Points closer than tol (metres) to a line or segment count as on it, so that
    # crossings exactly through vertices are not lost to rounding.
    tol = 1e-9 * max(1.0, float(np.max(np.abs(xy))))

    def orient(a, b, c):
        o = (b[..., 0] - a[..., 0]) * (c[..., 1] - a[..., 1]) - (b[..., 1] - a[..., 1]) * (
            c[..., 0] - a[..., 0]
        )
        return np.where(np.abs(o) <= tol * np.linalg.norm(b - a, axis=-1), 0.0, o)

    def on_segment(a, b, c):
        lo, hi = np.minimum(a, b) - tol, np.maximum(a, b) + tol
        return np.all((c >= lo) & (c <= hi), axis=-1)

    lo, hi = np.minimum(p, q) - tol, np.maximum(p, q) + tol
    for start in range(0, n, _CHUNK):
        rows = slice(start, min(start + _CHUNK, n))
        # Exact tests only for pairs whose bounding boxes overlap (few, for a
        # path that does not fold back on itself).
        near = np.all((lo[rows, None] <= hi[None]) & (lo[None] <= hi[rows, None]), axis=-1)
        i, j = np.nonzero(near)
        i = i + start
        keep = j > i + 1
        i, j = i[keep], j[keep]
        if len(i) == 0:
            continue
        pi, qi, pj, qj = p[i], q[i], p[j], q[j]
        o1, o2 = orient(pi, qi, pj), orient(pi, qi, qj)
        o3, o4 = orient(pj, qj, pi), orient(pj, qj, qi)
        meet = (o1 * o2 < 0) & (o3 * o4 < 0)
        meet |= (o1 == 0) & on_segment(pi, qi, pj)
        meet |= (o2 == 0) & on_segment(pi, qi, qj)
        meet |= (o3 == 0) & on_segment(pj, qj, pi)
        meet |= (o4 == 0) & on_segment(pj, qj, qi)
        if np.any(meet):
            return True
    return False
