"""Roadbook: the route ahead as egocentric waypoints, a next-turn cue and an instruction text.

This is the paper's high-level route encoding (§III-B). Given a world-frame
route polyline and the agent's pose, ``make_roadbook`` projects the pose onto
the route, samples ``R = horizon_m / step_m`` waypoints ahead of the projected
point (waypoint i at arc distance (i + 1) * step_m), expresses them in the
agent's egocentric frame (x forward, y left, metres), finds the next turn and
writes the instruction text.

Turns come from one of two sources:

* deployment: ``turns``, the manoeuvre list a navigation app's API returns,
  given as ``Turn`` records (direction plus either the manoeuvre's world
  position or its arc position along ``route_xy``); the caller maps the app's
  manoeuvre types onto "left"/"right" and drops the others (straight, merge...);
* training: corner detection on the route (``turns=None``); ``turns_from_corners``
  does the detection once so that a route shared by many steps can reuse it.
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence

import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.route import corners as corners_lib

DIRECTIONS = ("left", "right")


@dataclasses.dataclass(frozen=True)
class NextTurn:
    """The next turn on the route.

    Attributes:
      direction: "left" or "right".
      distance_m: arc distance along the route from the agent's projected
        position to the turn, metres (>= 0).
    """

    direction: str
    distance_m: float


@dataclasses.dataclass(frozen=True)
class Turn:
    """One manoeuvre of a navigation app's route (e.g. a Directions API step).

    Exactly one of ``position_xy`` and ``arc_m`` is given.

    Attributes:
      direction: "left" or "right".
      position_xy: world position of the manoeuvre (x, y), metres; it is
        projected onto the route.
      arc_m: arc position of the manoeuvre along the route, metres from its
        first vertex (what APIs that report cumulative step distances give).
    """

    direction: str
    position_xy: tuple[float, float] | None = None
    arc_m: float | None = None

    def __post_init__(self):
        if self.direction not in DIRECTIONS:
            raise ValueError(f"Turn.direction must be one of {DIRECTIONS}, got {self.direction!r}")
        if (self.position_xy is None) == (self.arc_m is None):
            raise ValueError(
                "Turn needs exactly one of position_xy and arc_m, got "
                f"position_xy={self.position_xy}, arc_m={self.arc_m}"
            )
        if self.arc_m is not None:
            value, ok = self.arc_m, np.ndim(self.arc_m) == 0 and np.isfinite(self.arc_m)
        else:
            value = self.position_xy
            ok = np.shape(value) == (2,) and bool(np.all(np.isfinite(value)))
        if not ok:
            raise ValueError(f"Turn position must be a finite arc_m or (x, y), got {value!r}")


@dataclasses.dataclass(frozen=True)
class RoadbookTemplate:
    """How a roadbook is written as text.

    ``text`` receives ``{waypoints}`` (each waypoint formatted with ``waypoint``
    from ``{x}``/``{y}`` and joined by ``separator``) and ``{cue}``. The cue is
    the ``turn`` sentence (``{direction}``, ``{distance}``) and/or the
    ``destination`` sentence (``{distance}``) joined by a space, or ``no_cue``.
    Coordinates are rounded to ``coordinate_decimals`` and distances to
    ``distance_decimals`` decimals. The default writes, e.g.::

        Route: (2, 0) (4, 0) ... (30, -10). Turn right in 30 meters.

    Integer metres keep the text short (about 5 tokens a waypoint) at 0.5 m
    resolution, small next to nav-app route noise of several metres.
    """

    text: str = "Route: {waypoints}. {cue}"
    waypoint: str = "({x}, {y})"
    separator: str = " "
    turn: str = "Turn {direction} in {distance} meters."
    destination: str = "The destination is {distance} meters ahead."
    no_cue: str = "Go straight."
    coordinate_decimals: int = 0
    distance_decimals: int = 0

    def __post_init__(self):
        for name, keys in (
            ("text", ("waypoints", "cue")),
            ("waypoint", ("x", "y")),
            ("turn", ("direction", "distance")),
            ("destination", ("distance",)),
        ):
            try:
                getattr(self, name).format(**{key: "" for key in keys})
            except (KeyError, IndexError, ValueError) as e:
                raise ValueError(
                    f"RoadbookTemplate.{name} may use only {{{'}, {'.join(keys)}}}, "
                    f"got {getattr(self, name)!r} ({e!r})"
                ) from None
        if self.waypoint.count("{x}") != 1 or self.waypoint.count("{y}") != 1:
            raise ValueError(
                f"RoadbookTemplate.waypoint must contain {{x}} and {{y}} once each, got {self.waypoint!r}"
            )
        for name in ("coordinate_decimals", "distance_decimals"):
            value = getattr(self, name)
            if int(value) != value or value < 0:
                raise ValueError(f"RoadbookTemplate.{name} must be an integer >= 0, got {value}")

    def render(
        self, waypoints: np.ndarray, next_turn: NextTurn | None, destination_m: float | None
    ) -> str:
        """Writes the instruction.

        Args:
          waypoints: (R, 2) egocentric metres.
          next_turn: the cue, or None.
          destination_m: distance to the destination along the route, metres, if
            it lies within the horizon, else None.
        Returns:
          The instruction text.
        """
        # Adding 0.0 turns the -0.0 that rounding small negatives gives into 0.0.
        coords = (np.round(waypoints, self.coordinate_decimals) + 0.0).ravel().tolist()
        points = _waypoints_format(self, len(waypoints)).format(*coords)
        df = f"{{:.{self.distance_decimals}f}}"
        cue = []
        if next_turn is not None:
            distance = round(next_turn.distance_m, self.distance_decimals) + 0.0
            cue.append(self.turn.format(direction=next_turn.direction, distance=df.format(distance)))
        if destination_m is not None:
            distance = round(destination_m, self.distance_decimals) + 0.0
            cue.append(self.destination.format(distance=df.format(distance)))
        return self.text.format(waypoints=points, cue=" ".join(cue) if cue else self.no_cue)


# The instruction forms a policy may read (``policy.transforms.InputSpec.instruction``):
# "roadbook", the paper's text (waypoints and cue), or "turn_cue", the cue alone, for a model that
# reads the waypoints as numbers (``models.roadbook_token``), at a tenth of the text's tokens.
INSTRUCTION_TEMPLATES = {"roadbook": RoadbookTemplate(), "turn_cue": RoadbookTemplate(text="{cue}")}
INSTRUCTIONS = tuple(INSTRUCTION_TEMPLATES)


def instruction_template(name: str) -> RoadbookTemplate:
    """The template of the instruction form ``name`` (one of ``INSTRUCTIONS``)."""
    if name not in INSTRUCTION_TEMPLATES:
        raise ValueError(f"instruction: expected one of {INSTRUCTIONS}, got {name!r}")
    return INSTRUCTION_TEMPLATES[name]


@functools.lru_cache(maxsize=64)
def _waypoints_format(template: RoadbookTemplate, num: int) -> str:
    """One format string for ``num`` waypoints taking x0, y0, x1, y1, ... positionally."""
    escape = lambda text: text.replace("{", "{{").replace("}", "}}")  # noqa: E731
    one, d = escape(template.waypoint), template.coordinate_decimals
    return escape(template.separator).join(
        one.replace("{{x}}", f"{{{2 * i}:.{d}f}}").replace("{{y}}", f"{{{2 * i + 1}:.{d}f}}")
        for i in range(num)
    )


@dataclasses.dataclass(frozen=True)
class Roadbook:
    """The route ahead of the agent.

    Attributes:
      waypoints: (R, 2) float32 egocentric metres (x forward, y left);
        waypoint i lies (i + 1) * step_m ahead along the route from the
        projected pose, held at the destination past the route's end.
      next_turn: the next turn ahead before the destination, or None.
      destination_ahead: the destination lies within the horizon.
      text: the instruction written by the template.
      progress_m: arc position of the agent's projection on the route, metres.
      remaining_m: route length left from the projection to the destination, metres.
      lateral_m: signed offset of the agent from the route, left positive, metres.
    """

    waypoints: np.ndarray
    next_turn: NextTurn | None
    destination_ahead: bool
    text: str
    progress_m: float
    remaining_m: float
    lateral_m: float


def turns_from_corners(
    route_xy, config: corners_lib.CornerConfig = corners_lib.CornerConfig()
) -> list[Turn]:
    """Turns of a route found by corner detection (the training-time source).

    Args:
      route_xy: (M, 2) world metres.
      config: corner-detector settings.
    Returns:
      ``Turn`` records with ``arc_m`` set, in route order; left turns are
      corners with positive (counter-clockwise) turning angle.
    """
    found = corners_lib.detect_route_corners(route_xy, config)
    return [
        Turn("left" if angle > 0 else "right", arc_m=float(arc))
        for angle, arc in zip(found.angle_rad.tolist(), found.arc_m.tolist())
    ]


def _check_turns(turns) -> None:
    if not isinstance(turns, Sequence):
        raise ValueError(f"turns must be a sequence of Turn or None, got {type(turns).__name__}")
    for i, turn in enumerate(turns):
        if not isinstance(turn, Turn):
            raise ValueError(f"turns[{i}] must be a Turn, got {type(turn).__name__}")


def _turn_arcs(turns: Sequence[Turn], route_xy: np.ndarray, arc: np.ndarray) -> np.ndarray:
    """Arc positions (T,) metres of validated turns along the route."""
    arcs = np.array([np.nan if t.arc_m is None else t.arc_m for t in turns], np.float64)
    by_position = np.isnan(arcs)
    if np.any(by_position):
        xy = np.array([turns[i].position_xy for i in np.flatnonzero(by_position)], np.float64)
        arcs[by_position] = geometry.project(route_xy, xy, arc).arc_m
    return arcs


def make_roadbook(
    route_xy,
    pose,
    *,
    horizon_m: float = 40.0,
    step_m: float = 2.0,
    turns: Sequence[Turn] | None = None,
    template: RoadbookTemplate = RoadbookTemplate(),
    corners: corners_lib.CornerConfig = corners_lib.CornerConfig(),
) -> Roadbook:
    """Builds the roadbook for one step.

    Args:
      route_xy: (M, 2) world-frame route polyline, metres; duplicate consecutive
        points are dropped.
      pose: (3,) agent pose [x, y, yaw] in the world frame (metres, radians);
        it is projected onto the globally nearest route point (the earliest
        one on a tie, e.g. where a route passes the same place twice).
      horizon_m: route length covered by the waypoints, metres.
      step_m: waypoint spacing along the route, metres; R = round(horizon_m / step_m)
        waypoints (20 for the defaults).
      turns: manoeuvres from a navigation app; None detects corners on the route.
        The cue is the first turn strictly ahead of the projected pose and at or
        before the route's end.
      template: text template and rounding.
      corners: corner-detector settings (used when ``turns`` is None).
    Returns:
      ``Roadbook``.
    Raises:
      ValueError: empty, single-point or non-finite route; non-finite pose; bad
        horizon/step; malformed turns.
    """
    route_xy = geometry.check_polyline(route_xy, "route_xy")
    pose = geometry.check_pose(pose, "pose")
    if not (np.isfinite(step_m) and step_m > 0):
        raise ValueError(f"step_m must be positive and finite, got {step_m}")
    if not (np.isfinite(horizon_m) and horizon_m >= step_m):
        raise ValueError(f"horizon_m must be finite and >= step_m={step_m}, got {horizon_m}")
    if turns is not None:
        _check_turns(turns)

    arc = geometry.arc_length(route_xy)
    length = arc[-1]
    here = geometry.project(route_xy, pose[:2], arc)
    progress = float(here.arc_m)
    num = int(round(horizon_m / step_m))
    ahead = progress + step_m * np.arange(1, num + 1)
    world = geometry.interpolate(route_xy, np.minimum(ahead, length), arc)
    waypoints = geometry.world_to_ego_points(world, pose).astype(np.float32)

    if turns is None:
        found = corners_lib.route_corners(route_xy, arc, corners)
        turn_arcs, left = found.arc_m, found.angle_rad > 0
    else:
        turn_arcs = _turn_arcs(turns, route_xy, arc)
        left = np.array([t.direction == "left" for t in turns], dtype=bool)
    upcoming = np.flatnonzero((turn_arcs > progress) & (turn_arcs <= length))
    next_turn = None
    if len(upcoming):
        first = upcoming[np.argmin(turn_arcs[upcoming])]
        next_turn = NextTurn("left" if left[first] else "right", float(turn_arcs[first] - progress))

    remaining = float(length - progress)
    destination_ahead = remaining <= horizon_m
    text = template.render(waypoints, next_turn, remaining if destination_ahead else None)
    return Roadbook(
        waypoints=waypoints,
        next_turn=next_turn,
        destination_ahead=bool(destination_ahead),
        text=text,
        progress_m=progress,
        remaining_m=remaining,
        lateral_m=float(here.lateral_m),
    )
