"""Heuristic Trajectory Lifting on paths with known geometry."""
import numpy as np
import pytest

from urbanvla_jax.route import corners as corners_lib
from urbanvla_jax.route import htl

# East 40 m, south 30 m (right turn), east 40 m (left turn).
TRUE_PATH = np.array([[0.0, 0.0], [40.0, 0.0], [40.0, -30.0], [80.0, -30.0]])
TRUE_CORNERS = np.array([[40.0, 0.0], [40.0, -30.0]])


def sampled(vertices, step):
    """Points every ``step`` metres along straight legs (leg lengths are multiples of step)."""
    legs = []
    for a, b in zip(vertices[:-1], vertices[1:]):
        n = int(round(np.linalg.norm(b - a) / step))
        legs.append(a + (b - a) * (np.arange(n) / n)[:, None])
    return np.concatenate(legs + [vertices[-1:]])


def distance_to(vertices, points):
    """Distance of each point to the polyline, by clamped projection on every leg."""
    best = np.full(len(points), np.inf)
    for a, b in zip(vertices[:-1], vertices[1:]):
        d = b - a
        t = np.clip((points - a) @ d / (d @ d), 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(points - (a + t[:, None] * d), axis=1))
    return best


def test_savitzky_golay_reduces_jitter_error():
    true = sampled(TRUE_PATH, 0.5)  # walking at 1 m/s, 2 Hz
    noisy = true + np.random.default_rng(0).normal(0.0, 0.5, true.shape)
    before = np.sqrt(np.mean(distance_to(TRUE_PATH, noisy) ** 2))
    after = np.sqrt(np.mean(distance_to(TRUE_PATH, htl.denoise(noisy)) ** 2))
    # Distance to the path sees roughly the across-path noise component: ~0.5 m.
    assert 0.4 < before < 0.6
    assert after < 0.6 * before


def test_quality_filter_reasons():
    loop = sampled(np.array([[0.0, 0.0], [30.0, 0.0], [30.0, 10.0], [20.0, 10.0], [20.0, -10.0]]), 0.5)
    assert htl.lift(loop, 0, source="sim") == (None, htl.Rejection.SELF_INTERSECTING, None)
    assert htl.lift_route(loop, 0, source="web") is None
    short = sampled(np.array([[0.0, 0.0], [12.0, 0.0]]), 0.5)
    assert htl.lift(short, 0, source="sim").reason is htl.Rejection.TOO_SHORT
    jump = sampled(TRUE_PATH, 0.5)
    jump[60:] += np.array([0.0, 20.0])
    assert htl.lift(jump, 0, source="web").reason is htl.Rejection.JUMP


@pytest.mark.parametrize("source", ["sim", "web"])
def test_lifted_route_stays_in_corridor_and_keeps_turns(source):
    config = htl.HTLConfig()
    true = sampled(TRUE_PATH, 0.5)
    if source == "web":
        true = true + np.random.default_rng(1).normal(0.0, 0.2, true.shape)
    deviations = []
    for seed in range(8):
        route = htl.lift_route(true, np.random.default_rng(seed), source=source, config=config)
        assert route is not None
        gaps = np.linalg.norm(np.diff(route, axis=0), axis=1)
        # Points are output_step_m apart along the route: chords are at most that.
        assert np.all(gaps <= config.output_step_m + 1e-9) and np.all(gaps[:-1] > 0.9 * config.output_step_m)
        dist = distance_to(TRUE_PATH, route)
        # Corridor around the true path; web jitter of 0.2 m adds to what the filter leaves.
        assert dist.max() <= config.corridor_m + (0.05 if source == "sim" else 0.5)
        deviations.append(dist.mean())
        found = corners_lib.detect_route_corners(route)
        assert np.sign(found.angle_rad).tolist() == [-1, 1]   # right, then left
        arc = np.concatenate([[0.0], np.cumsum(gaps)])
        points = np.stack([np.interp(found.arc_m, arc, route[:, i]) for i in range(2)], 1)
        # A corner moves at most by the shifted lines' meeting point: sqrt(2) * corridor.
        assert np.all(np.linalg.norm(points - TRUE_CORNERS, axis=1) <= np.sqrt(2) * config.corridor_m + 1.0)
    # The route is perturbed, differently per seed.
    assert max(deviations) > 0.5 and np.std(deviations) > 0.05


def test_deterministic_given_rng():
    true = sampled(TRUE_PATH, 0.5)
    a = htl.lift_route(true, np.random.default_rng(7), source="sim")
    b = htl.lift_route(true, np.random.default_rng(7), source="sim")
    c = htl.lift_route(true, np.random.default_rng(8), source="sim")
    np.testing.assert_array_equal(a, b)
    assert a.shape != c.shape or not np.allclose(a, c)


def test_bad_input():
    with pytest.raises(ValueError, match="source"):
        htl.lift(sampled(TRUE_PATH, 0.5), 0, source="video")
    with pytest.raises(ValueError, match="trajectory_xy"):
        htl.lift(np.array([[0.0, 0.0], [np.nan, 1.0]]), 0)
    with pytest.raises(ValueError, match="trajectory_xy"):
        htl.lift(np.array([[0.0, 0.0]]), 0)
    with pytest.raises(ValueError, match="sg_window"):
        htl.HTLConfig(sg_window=10)
    with pytest.raises(ValueError, match="merge_m"):
        htl.HTLConfig(merge_m=5.0)


def test_noise_levels_match_the_configured_sigmas():
    straight = sampled(np.array([[0.0, 0.0], [300.0, 0.0]]), 1.0)
    rng = np.random.default_rng(0)
    # Smooth noise only: lateral offset (y, the path runs along x) has std noise_sigma_m.
    smooth = htl.HTLConfig(segment_sigma_m=0.0, noise_sigma_m=0.75, corridor_m=50.0, smooth_m=0.0)
    y = np.concatenate([htl.lift_route(straight, rng, source="sim", config=smooth)[:, 1] for _ in range(20)])
    assert abs(y.std() - 0.75) < 0.1
    # Segment offset only: one segment, a constant offset drawn with std segment_sigma_m.
    offset = htl.HTLConfig(segment_sigma_m=1.5, noise_sigma_m=0.0, corridor_m=50.0)
    routes = [htl.lift_route(straight, rng, source="sim", config=offset) for _ in range(150)]
    assert all(np.ptp(r[5:-5, 1]) < 1e-9 for r in routes)
    assert abs(np.std([r[10, 1] for r in routes]) - 1.5) < 0.2
