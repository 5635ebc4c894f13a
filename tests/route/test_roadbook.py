"""Roadbook: waypoints, next-turn cue, destination flag and text on hand-built routes."""
import numpy as np
import pytest

from urbanvla_jax.route import roadbook as rb

L_ROUTE = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, -50.0]])  # east 30 m, then south (right)


def l_shaped_waypoints():
    """Hand-computed waypoints for L_ROUTE from pose (0, 0, 0): 2 m steps along the route."""
    s = 2.0 * np.arange(1, 21)
    return np.stack([np.minimum(s, 30.0), -np.maximum(s - 30.0, 0.0)], 1)


def rotate(points, angle):
    c, s = np.cos(angle), np.sin(angle)
    return points @ np.array([[c, s], [-s, c]])


def test_l_shaped_route_corner_30m_ahead():
    book = rb.make_roadbook(L_ROUTE, [0.0, 0.0, 0.0])
    assert book.waypoints.shape == (20, 2)
    np.testing.assert_allclose(book.waypoints, l_shaped_waypoints(), atol=1e-5)
    gaps = np.linalg.norm(np.diff(book.waypoints, axis=0), axis=1)
    np.testing.assert_allclose(gaps, 2.0, atol=1e-5)
    assert book.next_turn.direction == "right"
    assert abs(book.next_turn.distance_m - 30.0) <= 2.0
    assert not book.destination_ahead
    assert book.text.endswith(f"Turn right in {round(book.next_turn.distance_m)} meters.")
    assert book.text.startswith("Route: (2, 0) (4, 0) (6, 0)")
    assert "(30, 0) (30, -2) (30, -4)" in book.text


@pytest.mark.parametrize("angle", [0.7, np.pi / 2, -2.5, np.pi])
def test_roadbook_is_invariant_to_a_rigid_motion_of_the_world(angle):
    offset = np.array([120.0, -45.0])
    route = rotate(L_ROUTE, angle) + offset
    book = rb.make_roadbook(route, [offset[0], offset[1], angle])
    np.testing.assert_allclose(book.waypoints, l_shaped_waypoints(), atol=1e-4)
    assert book.next_turn.direction == "right"
    assert abs(book.next_turn.distance_m - 30.0) <= 2.0


def test_pose_part_way_and_off_route():
    # 10 m along, 1 m left of the route, facing the route direction.
    book = rb.make_roadbook(L_ROUTE, [10.0, 1.0, 0.0])
    assert book.progress_m == pytest.approx(10.0)
    assert book.lateral_m == pytest.approx(1.0)
    assert book.remaining_m == pytest.approx(70.0)
    np.testing.assert_allclose(book.waypoints[0], [2.0, -1.0], atol=1e-5)
    np.testing.assert_allclose(book.waypoints[9], [20.0, -1.0], atol=1e-5)   # at the corner
    np.testing.assert_allclose(book.waypoints[19], [20.0, -21.0], atol=1e-5)
    assert abs(book.next_turn.distance_m - 20.0) <= 2.0


def test_straight_route_has_no_cue():
    book = rb.make_roadbook(np.array([[0.0, 0.0], [200.0, 0.0]]), [0.0, 0.0, 0.0])
    assert book.next_turn is None and not book.destination_ahead
    np.testing.assert_allclose(book.waypoints[:, 0], 2.0 * np.arange(1, 21), atol=1e-5)
    assert book.text.endswith("(40, 0). Go straight.")


def test_route_ending_12m_ahead_holds_waypoints_and_flags_destination():
    route = np.array([[-20.0, 0.0], [12.0, 0.0]])
    book = rb.make_roadbook(route, [0.0, 0.5, 0.0])
    want = np.stack([np.minimum(2.0 * np.arange(1, 21), 12.0), np.full(20, -0.5)], 1)
    np.testing.assert_allclose(book.waypoints, want, atol=1e-5)
    assert book.destination_ahead and book.next_turn is None
    assert book.remaining_m == pytest.approx(12.0)
    assert book.text.endswith("The destination is 12 meters ahead.")
    # Rounding -0.5 to integers must not print "-0".
    assert "-0" not in book.text


def test_turn_and_destination_cues_together():
    route = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 20.0]])
    book = rb.make_roadbook(route, [0.0, 0.0, 0.0])
    assert book.next_turn.direction == "left" and book.destination_ahead
    assert book.text.endswith(
        f"Turn left in {round(book.next_turn.distance_m)} meters. The destination is 30 meters ahead."
    )


def test_turns_from_a_navigation_app():
    # The app says "left" at the vertex: its word wins over the geometry.
    by_position = [rb.Turn("left", position_xy=(30.2, 0.3))]
    book = rb.make_roadbook(L_ROUTE, [5.0, 0.0, 0.0], turns=by_position)
    assert book.next_turn == rb.NextTurn("left", pytest.approx(25.0))
    by_arc = [rb.Turn("right", arc_m=3.0), rb.Turn("left", arc_m=30.0), rb.Turn("right", arc_m=60.0)]
    book = rb.make_roadbook(L_ROUTE, [5.0, 0.0, 0.0], turns=by_arc)
    assert book.next_turn == rb.NextTurn("left", pytest.approx(25.0))    # arc 3 m is behind
    book = rb.make_roadbook(L_ROUTE, [35.0, -10.0, -np.pi / 2], turns=by_arc)
    assert book.next_turn == rb.NextTurn("right", pytest.approx(20.0))
    book = rb.make_roadbook(L_ROUTE, [30.0, -45.0, -np.pi / 2], turns=by_arc)
    assert book.next_turn is None
    assert rb.make_roadbook(L_ROUTE, [0.0, 0.0, 0.0], turns=[]).next_turn is None


def test_turns_from_corners_lists_route_turns():
    route = np.array([[0.0, 0.0], [30.0, 0.0], [30.0, -40.0], [70.0, -40.0]])
    turns = rb.turns_from_corners(route)
    assert [t.direction for t in turns] == ["right", "left"]
    np.testing.assert_allclose([t.arc_m for t in turns], [30.0, 70.0], atol=1.0)


def test_configurable_template_and_rounding():
    template = rb.RoadbookTemplate(
        text="<{waypoints}> {cue}", waypoint="[{y};{x}]", separator=",", no_cue="Keep going.",
        coordinate_decimals=1,
    )
    book = rb.make_roadbook(
        np.array([[0.0, 0.0], [100.0, 0.0]]), [0.0, 0.25, 0.0], horizon_m=6.0, step_m=2.0,
        template=template,
    )
    assert book.text == "<[-0.2;2.0],[-0.2;4.0],[-0.2;6.0]> Keep going."
    with pytest.raises(ValueError, match="waypoint"):
        rb.RoadbookTemplate(waypoint="({x})")
    with pytest.raises(ValueError, match="turn"):
        rb.RoadbookTemplate(turn="Turn {side}")


def test_duplicate_points_are_dropped():
    doubled = np.repeat(L_ROUTE, 2, axis=0)
    a = rb.make_roadbook(doubled, [3.0, 0.0, 0.1])
    b = rb.make_roadbook(L_ROUTE, [3.0, 0.0, 0.1])
    np.testing.assert_array_equal(a.waypoints, b.waypoints)
    assert a.text == b.text


@pytest.mark.parametrize(
    "route, pose, kwargs, match",
    [
        (np.zeros((0, 2)), [0, 0, 0], {}, "route_xy"),
        (np.array([[1.0, 1.0]]), [0, 0, 0], {}, "route_xy"),
        (np.array([[0.0, 0.0], [np.nan, 1.0]]), [0, 0, 0], {}, "route_xy"),
        (np.array([[0.0, 0.0], [np.inf, 1.0]]), [0, 0, 0], {}, "route_xy"),
        (L_ROUTE, [0.0, np.inf, 0.0], {}, "pose"),
        (L_ROUTE, [0.0, 0.0], {}, "pose"),
        (L_ROUTE, [0, 0, 0], {"step_m": 0.0}, "step_m"),
        (L_ROUTE, [0, 0, 0], {"horizon_m": 1.0}, "horizon_m"),
        (L_ROUTE, [0, 0, 0], {"turns": [("left", 3.0)]}, "turns"),
    ],
)
def test_bad_input(route, pose, kwargs, match):
    with pytest.raises(ValueError, match=match):
        rb.make_roadbook(route, pose, **kwargs)


def test_bad_turn_records():
    with pytest.raises(ValueError, match="direction"):
        rb.Turn("straight", arc_m=3.0)
    with pytest.raises(ValueError, match="exactly one"):
        rb.Turn("left", position_xy=(0.0, 0.0), arc_m=3.0)
    with pytest.raises(ValueError, match="finite"):
        rb.Turn("left", arc_m=float("nan"))


def test_the_turn_cue_instruction_is_the_cue_alone():
    pose = [0.0, 0.0, 0.0]
    book = rb.make_roadbook(L_ROUTE, pose, template=rb.instruction_template("turn_cue"))
    assert book.text == "Turn right in 30 meters."
    np.testing.assert_allclose(book.waypoints, l_shaped_waypoints(), atol=1e-5)   # still computed
    paper = rb.make_roadbook(L_ROUTE, pose, template=rb.instruction_template("roadbook"))
    assert paper.text.startswith("Route: (2, 0) (4, 0) (6, 0)") and paper.text.endswith(book.text)
    ending = rb.make_roadbook([[0.0, 0.0], [12.0, 0.0]], pose, template=rb.instruction_template("turn_cue"))
    assert ending.text == "The destination is 12 meters ahead."
    with pytest.raises(ValueError, match=r"instruction: expected one of \('roadbook', 'turn_cue'\), got 'cue'"):
        rb.instruction_template("cue")
