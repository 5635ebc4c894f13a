"""Benchmark: one step's roadbook on a realistic 200 m route.

Times ``make_roadbook`` (projection, 20 waypoints, corner detection for the cue,
text) against a baseline run in the same process: the same algorithm written
the naive way, with Python loops over route points (projection segment by
segment, resampling and turning angles point by point). The baseline's output
is checked against the vectorised one first, so both do the same work.

Times are process CPU time per call (best of 7 runs). Two routes of 200 m with three corners:
a nav-app polyline (vertices every ~10 m) and a dense one (a vertex every 1 m, like a simulator
path).

    python bench/roadbook.py
"""
from __future__ import annotations

import math
import time
import timeit

import numpy as np

from urbanvla_jax.route import corners as corners_lib
from urbanvla_jax.route import roadbook


def route_200m(spacing_m: float, rng: np.random.Generator) -> np.ndarray:
    """(M, 2): legs of 60, 50, 40, 50 m with turns right, left, right, a little noise."""
    legs, heading, start = [], 0.0, np.zeros(2)
    for length, turn in [(60.0, 0.0), (50.0, -np.pi / 2), (40.0, np.pi / 2), (50.0, -np.pi / 2)]:
        heading += turn
        n = int(round(length / spacing_m))
        t = np.arange(n)[:, None] * (length / n)
        legs.append(start + t * [math.cos(heading), math.sin(heading)])
        start = start + length * np.array([math.cos(heading), math.sin(heading)])
    xy = np.concatenate(legs + [start[None]])
    xy[1:-1] += rng.normal(0.0, 0.05, xy[1:-1].shape)
    return xy


def naive_roadbook(route_xy, pose, horizon_m=40.0, step_m=2.0, config=corners_lib.CornerConfig()):
    """The same roadbook with Python loops over points (the baseline)."""
    pts = [(float(x), float(y)) for x, y in route_xy]
    keep = [pts[0]] + [p for p, q in zip(pts[1:], pts[:-1]) if p != q]
    arc = [0.0]
    for (x0, y0), (x1, y1) in zip(keep[:-1], keep[1:]):
        arc.append(arc[-1] + math.hypot(x1 - x0, y1 - y0))
    px, py, yaw = (float(v) for v in pose)
    best = (math.inf, 0.0, 0.0)
    for i in range(len(keep) - 1):
        (x0, y0), (x1, y1) = keep[i], keep[i + 1]
        dx, dy = x1 - x0, y1 - y0
        t = min(1.0, max(0.0, ((px - x0) * dx + (py - y0) * dy) / (dx * dx + dy * dy)))
        cx, cy = x0 + t * dx, y0 + t * dy
        d2 = (px - cx) ** 2 + (py - cy) ** 2
        if d2 < best[0]:
            best = (d2, arc[i] + t * (arc[i + 1] - arc[i]), 0.0)
    progress, length = best[1], arc[-1]

    def at(s):
        s = min(max(s, 0.0), length)
        i = 0
        while i < len(arc) - 2 and arc[i + 1] < s:
            i += 1
        t = (s - arc[i]) / (arc[i + 1] - arc[i])
        return keep[i][0] + t * (keep[i + 1][0] - keep[i][0]), keep[i][1] + t * (keep[i + 1][1] - keep[i][1])

    c, s = math.cos(yaw), math.sin(yaw)
    waypoints = []
    for i in range(int(round(horizon_m / step_m))):
        wx, wy = at(progress + (i + 1) * step_m)
        waypoints.append((c * (wx - px) + s * (wy - py), -s * (wx - px) + c * (wy - py)))

    count = int(math.floor(length / config.step_m + 1e-9)) + 1
    dense_arc = [i * config.step_m for i in range(count)]
    if length - dense_arc[-1] > 1e-9 * max(1.0, length):
        dense_arc.append(length)
    dense = [at(a) for a in dense_arc]
    k = config.k
    angle = [0.0] * len(dense)
    for i in range(k, len(dense) - k):
        bx, by = dense[i][0] - dense[i - k][0], dense[i][1] - dense[i - k][1]
        ax, ay = dense[i + k][0] - dense[i][0], dense[i + k][1] - dense[i][1]
        angle[i] = math.atan2(bx * ay - by * ax, bx * ax + by * ay)
    runs, i = [], 0
    while i < len(angle):
        if abs(angle[i]) > config.min_angle_rad:
            j = i
            while j + 1 < len(angle) and abs(angle[j + 1]) > config.min_angle_rad and (
                (angle[j + 1] > 0) == (angle[i] > 0)
            ):
                j += 1
            runs.append((i + j) // 2)
            i = j + 1
        else:
            i += 1
    accepted = []
    for i in sorted(runs, key=lambda i: -abs(angle[i])):
        if all(abs(min(i * config.step_m, length) - min(j * config.step_m, length)) >= config.min_spacing_m
               for j in accepted):
            accepted.append(i)
    next_turn = None
    for i in sorted(accepted):
        a = min(i * config.step_m, length)
        if progress < a <= length:
            next_turn = roadbook.NextTurn("left" if angle[i] > 0 else "right", a - progress)
            break
    remaining = length - progress
    text = roadbook.RoadbookTemplate().render(
        np.asarray(waypoints), next_turn, remaining if remaining <= horizon_m else None
    )
    return np.asarray(waypoints, np.float32), next_turn, text


def best_of(fn, number: int, repeat: int = 7) -> float:
    """Process CPU seconds per call, best of ``repeat`` runs.

    CPU time rather than wall time: on a machine whose cores are shared, wall
    time mostly measures the other processes.
    """
    return min(timeit.repeat(fn, number=number, repeat=repeat, timer=time.process_time)) / number


def main() -> None:
    rng = np.random.default_rng(0)
    pose = np.array([20.0, 1.0, 0.1])
    print("CPU time per call (best of 7 runs)")
    print("route                 M   make_roadbook   naive loops   naive/vectorised")
    for name, spacing in [("nav-app (10 m)", 10.0), ("dense (1 m)", 1.0)]:
        route = route_200m(spacing, rng)
        book = roadbook.make_roadbook(route, pose)
        waypoints, next_turn, text = naive_roadbook(route, pose)
        np.testing.assert_allclose(book.waypoints, waypoints, atol=1e-4)
        assert book.next_turn.direction == next_turn.direction and text == book.text, (book.text, text)
        fast = best_of(lambda route=route: roadbook.make_roadbook(route, pose), 300)
        slow = best_of(lambda route=route: naive_roadbook(route, pose), 30)
        print(f"{name:18s} {len(route):4d}   {fast * 1e6:9.1f} us   {slow * 1e6:9.1f} us   {slow / fast:8.1f}x")


if __name__ == "__main__":
    main()
