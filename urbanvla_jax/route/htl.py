"""Heuristic Trajectory Lifting (HTL, paper §III-C): a navigation-app-like route from a driven path.

Training needs the kind of route a navigation app gives at deployment, not the
true path. HTL lifts one out of a trajectory:

1. web trajectories (poses recovered from videos) are denoised with a
   Savitzky-Golay filter; simulator trajectories are used as they are;
2. a quality filter rejects paths with implausible jumps, paths shorter than a
   minimum length and self-intersecting paths;
3. the corner detector's turning points split the path into segments;
4. each segment is moved sideways by its own Gaussian offset plus smooth
   low-frequency Gaussian noise (clipped to a corridor around the path),
   neighbouring segments are joined where their shifted lines meet near the
   turning point, the join is smoothed, points are pulled back into the
   corridor and the result is resampled at a fixed step.

Everything is deterministic given the ``rng`` argument.
"""
from __future__ import annotations

import dataclasses
import enum
from typing import NamedTuple

import numpy as np
import scipy.ndimage
import scipy.signal
import scipy.spatial

from urbanvla_jax import geometry
from urbanvla_jax.route import corners as corners_lib

SOURCES = ("web", "sim")


class Rejection(str, enum.Enum):
    """Why the quality filter dropped a trajectory."""

    JUMP = "jump"
    TOO_SHORT = "too_short"
    SELF_INTERSECTING = "self_intersecting"


@dataclasses.dataclass(frozen=True)
class HTLConfig:
    """Heuristic Trajectory Lifting settings (lengths in metres).

    Attributes:
      sg_window: Savitzky-Golay window in samples (odd), web source only;
        shortened to the trajectory's length when needed.
      sg_polyorder: Savitzky-Golay polynomial order.
      max_step_m: largest plausible distance between consecutive samples;
        anything larger is a jump (GNSS/SLAM glitch, cut in the video).
      min_length_m: shortest path kept.
      step_m: working resampling step.
      corners: corner-detector settings for the turning points.
      segment_sigma_m: std of each segment's lateral offset.
      noise_sigma_m: std of the smooth lateral noise.
      noise_length_m: correlation length (Gaussian kernel std) of that noise.
      corridor_m: largest distance of the lifted route from the path.
      merge_m: shifted segments are cut this far before/after a turning point
        and joined where their lines meet; at most half the corner spacing.
      smooth_m: Gaussian smoothing std applied to the joined route.
      output_step_m: spacing of the returned route.
    """

    sg_window: int = 11
    sg_polyorder: int = 3
    max_step_m: float = 5.0
    min_length_m: float = 20.0
    step_m: float = 1.0
    corners: corners_lib.CornerConfig = corners_lib.CornerConfig()
    segment_sigma_m: float = 1.5
    noise_sigma_m: float = 0.75
    noise_length_m: float = 10.0
    corridor_m: float = 4.0
    merge_m: float = 3.0
    smooth_m: float = 1.0
    output_step_m: float = 1.0

    def __post_init__(self):
        if int(self.sg_window) != self.sg_window or self.sg_window < 3 or self.sg_window % 2 == 0:
            raise ValueError(f"sg_window must be an odd integer >= 3, got {self.sg_window}")
        if not 0 <= self.sg_polyorder < self.sg_window:
            raise ValueError(
                f"sg_polyorder must be in [0, sg_window={self.sg_window}), got {self.sg_polyorder}"
            )
        for name in ("max_step_m", "step_m", "corridor_m", "merge_m", "output_step_m",
                     "noise_length_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        for name in ("min_length_m", "segment_sigma_m", "noise_sigma_m", "smooth_m"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be finite and >= 0, got {value}")
        if self.merge_m > self.corners.min_spacing_m / 2:
            raise ValueError(
                f"merge_m must be <= corners.min_spacing_m / 2 = {self.corners.min_spacing_m / 2}, "
                f"got {self.merge_m}"
            )


class Lifted(NamedTuple):
    """Outcome of lifting one trajectory.

    Fields:
      route: (K, 2) float64 world metres, points ``output_step_m`` apart along
        the route, or None when rejected.
      reason: the ``Rejection``, or None when lifted.
      reference: (M, 2) the path the route was lifted from (denoised for web
        input, duplicates dropped), or None when rejected.
    """

    route: np.ndarray | None
    reason: Rejection | None
    reference: np.ndarray | None


def denoise(trajectory_xy, config: HTLConfig = HTLConfig()) -> np.ndarray:
    """Savitzky-Golay smoothing of a web trajectory, per coordinate over time.

    Args:
      trajectory_xy: (M, 2) world metres, samples in time order.
      config: ``sg_window`` (shortened to the largest odd length <= M) and
        ``sg_polyorder``; with too few samples for the order it is returned as is.
    Returns:
      (M', 2) float64 metres with duplicate consecutive points dropped.
    Raises:
      ValueError: bad trajectory (see ``geometry.check_polyline``).
    """
    xy = geometry.check_polyline(trajectory_xy, "trajectory_xy")
    window = min(config.sg_window, len(xy) - (1 - len(xy) % 2))
    if window <= config.sg_polyorder:
        return xy
    smooth = scipy.signal.savgol_filter(xy, window, config.sg_polyorder, axis=0, mode="interp")
    return geometry.check_polyline(smooth, "trajectory_xy")


def check_quality(raw_xy: np.ndarray, reference_xy: np.ndarray, config: HTLConfig) -> Rejection | None:
    """The quality filter.

    Args:
      raw_xy: (M, 2) validated input samples, metres (jumps are judged on these).
      reference_xy: (M', 2) validated denoised path, metres.
      config: thresholds.
    Returns:
      The first failed check (jump, too short, self-intersecting), or None.
    """
    if np.max(np.hypot(*np.diff(raw_xy, axis=0).T)) > config.max_step_m:
        return Rejection.JUMP
    if geometry.arc_length(reference_xy)[-1] < config.min_length_m:
        return Rejection.TOO_SHORT
    if geometry.self_intersects(geometry.resample(reference_xy, config.step_m)):
        return Rejection.SELF_INTERSECTING
    return None


def _smooth_noise(rng: np.random.Generator, num: int, config: HTLConfig) -> np.ndarray:
    """(num,) zero-mean Gaussian noise, std noise_sigma_m, correlated over noise_length_m."""
    sigma = config.noise_length_m / config.step_m
    smooth = scipy.ndimage.gaussian_filter1d(rng.standard_normal(num), sigma, mode="reflect")
    # Filtering unit white noise with weights g leaves std sqrt(sum g^2); the
    # weights are scipy's (unit-sum Gaussian truncated at 4 sigma).
    x = np.arange(-int(4.0 * sigma + 0.5), int(4.0 * sigma + 0.5) + 1)
    g = np.exp(-0.5 * (x / sigma) ** 2)
    g /= g.sum()
    return config.noise_sigma_m * smooth / np.sqrt(np.sum(g**2))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _join(path, shifted, corner: int, start: int, w: int, max_dist: float):
    """How the shifted segments before and after turning point ``corner`` are joined.

    The end line of the segment before (through ``shifted[corner - w]`` along
    the path's direction there) is intersected with the start line of the
    segment after (through ``shifted[corner + w]``). Shifted points beyond the
    meeting point along either line are dropped, so an inner-side offset does
    not loop and an outer-side one does not leave a gap.

    Args:
      path: (n, 2) evenly resampled path; shifted: (n, 2) its shifted points.
      corner: index of the turning point; start: first index still to emit.
      w: cut distance in points; max_dist: meeting points farther than this
        from the turning point (near-reversals) are not used.
    Returns:
      (last index kept before, first index kept after, meeting point (2,) or
      None to join the cut ends directly).
    """
    n = len(path)
    a, b = max(corner - w, start), min(corner + w, n - 1)
    u = _unit(path[a] - path[max(a - w, 0)] if a > 0 else path[corner] - path[0])
    v = _unit(path[min(b + w, n - 1)] - path[b] if b < n - 1 else path[-1] - path[corner])
    denom = u[0] * v[1] - u[1] * v[0]
    if abs(denom) < np.sin(np.deg2rad(20.0)):
        return a, b, None
    d = shifted[b] - shifted[a]
    meet = shifted[a] + (d[0] * v[1] - d[1] * v[0]) / denom * u
    if np.linalg.norm(meet - path[corner]) > max_dist:
        return a, b, None
    before = np.flatnonzero((shifted[start:a + 1] - meet) @ u < 0)
    after = np.flatnonzero((shifted[b:] - meet) @ v > 0)
    last = start + before[-1] if len(before) else start - 1
    first = b + after[0] if len(after) else n
    return last, first, meet


def _clamp_to_corridor(route: np.ndarray, path: np.ndarray, corridor_m: float) -> np.ndarray:
    """Moves points farther than corridor_m from the path onto the corridor's edge."""
    # A point within corridor_m of a path vertex is within it of the path, so
    # only the others need the exact (all-segments) projection.
    near_vertex, _ = scipy.spatial.cKDTree(path).query(route)
    check = np.flatnonzero(near_vertex > corridor_m)
    if len(check) == 0:
        return route
    proj = geometry.project(path, route[check])
    dist = np.abs(proj.lateral_m)
    scale = np.where(dist > corridor_m, corridor_m / np.maximum(dist, 1e-12), 1.0)
    route = route.copy()
    route[check] = proj.closest + (route[check] - proj.closest) * scale[:, None]
    return route


def lift(trajectory_xy, rng, *, source: str = "web", config: HTLConfig = HTLConfig()) -> Lifted:
    """Lifts a navigation-app-like route out of a trajectory, with the reason if rejected.

    Args:
      trajectory_xy: (M, 2) world metres in time order (duplicate consecutive
        points, e.g. while standing still, are dropped).
      rng: ``np.random.Generator`` (or a seed for ``np.random.default_rng``).
      source: "web" (denoised first) or "sim" (used as is).
      config: settings.
    Returns:
      ``Lifted``.
    Raises:
      ValueError: bad trajectory (empty, single point, NaN/inf) or source.
    """
    if source not in SOURCES:
        raise ValueError(f"source must be one of {SOURCES}, got {source!r}")
    raw = geometry.check_polyline(trajectory_xy, "trajectory_xy")
    reference = denoise(raw, config) if source == "web" else raw
    reason = check_quality(raw, reference, config)
    if reason is not None:
        return Lifted(None, reason, None)
    rng = np.random.default_rng(rng)

    ref_arc = geometry.arc_length(reference)
    arc = geometry.resample_arcs(ref_arc[-1], config.step_m)
    path = geometry.interpolate(reference, arc, ref_arc)
    found = corners_lib.route_corners(reference, ref_arc, config.corners)
    segment = np.searchsorted(found.arc_m, arc, side="right")
    offsets = rng.normal(0.0, config.segment_sigma_m, len(found.arc_m) + 1)
    lateral = np.clip(offsets[segment] + _smooth_noise(rng, len(path), config),
                      -config.corridor_m, config.corridor_m)
    tangent = np.gradient(path, axis=0)
    normal = np.stack([-tangent[:, 1], tangent[:, 0]], -1) / np.linalg.norm(tangent, axis=1)[:, None]
    shifted = path + lateral[:, None] * normal

    # Python loop over the few turning points, not over points.
    w = max(1, int(round(config.merge_m / config.step_m)))
    max_dist = 2.0 * config.corridor_m + config.merge_m
    pieces, start = [], 0
    for corner in np.rint(found.arc_m / config.step_m).astype(int).tolist():
        if corner >= len(path) - 1 or corner < start:
            continue
        last, first, meet = _join(path, shifted, corner, start, w, max_dist)
        pieces.append(shifted[start:last + 1])
        if meet is not None:
            pieces.append(meet[None])
        start = first
    pieces.append(shifted[start:])
    joined = geometry.check_polyline(np.concatenate(pieces), "lifted route")

    route = geometry.resample(joined, config.step_m)
    if config.smooth_m > 0 and len(route) > 2:
        route = scipy.ndimage.gaussian_filter1d(route, config.smooth_m / config.step_m, axis=0,
                                                mode="nearest")
    route = _clamp_to_corridor(route, reference, config.corridor_m)
    route = geometry.resample(geometry.check_polyline(route, "lifted route"), config.output_step_m)
    return Lifted(route, None, reference)


def lift_route(trajectory_xy, rng, *, source: str = "web", config: HTLConfig = HTLConfig()):
    """Lifts a navigation-app-like route out of a trajectory.

    Args: as ``lift``.
    Returns:
      (K, 2) float64 world metres, or None when the quality filter rejects the
      trajectory (``lift`` gives the reason).
    """
    return lift(trajectory_xy, rng, source=source, config=config).route
