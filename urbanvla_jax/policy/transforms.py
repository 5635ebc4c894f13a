"""Observation -> model inputs, the one definition shared by the training pipeline and every policy.

Training samples (``data.pipeline``) and deployed policies (checkpoint, exported bundle, server)
build their model inputs with one function, ``model_inputs``, from an ``InputSpec`` stored with
the run, so what the model saw in training is what it sees on the robot (no train/serve skew;
``tests/policy/test_transforms.py`` replays a recorded episode through both):

* the frame window: T frames ``frame_stride`` decisions apart, ending at the newest; frames
  before the episode start are zeros, masked, at the times they would have had. A frame sits at
  its time relative to the newest frame when both are known (a dataset's recorded ``time_s``, a
  deployed policy's ``image_time`` capture times, ``frame_times``), at its nominal time otherwise;
* images resized to the model's (H, W) with area interpolation;
* cameras: their azimuths (radians, CCW from the heading) padded to the model's C with a mask;
* the roadbook at the (GNSS) pose: its instruction text (the paper's roadbook text, or the
  next-turn cue alone: ``InputSpec.instruction``) tokenized and right-padded to L tokens, and its
  R egocentric waypoints (metres, x forward, y left).

Observation fields and model input names: ``urbanvla_jax.keys``. Observations come as
attributes (the simulator's ``Observation``) or mapping keys.
"""
from __future__ import annotations

import dataclasses
import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.keys import (
    IMAGE_TIME_KEY,
    INPUT_KEYS,
    OBSERVATION_KEYS,
    ROADBOOK_KEY,
    SCENE_KEY,
    TRAJECTORY_KIND,
    TURNS_KEY,
)
from urbanvla_jax.route.roadbook import DIRECTIONS, NextTurn, Turn, instruction_template, make_roadbook
from urbanvla_jax.text import chat
from urbanvla_jax.text.tokenizer import Tokenizer

# Mid-grey, what a policy with ``InputSpec.grey_cameras`` sees.
GREY = 128
# The paper's roadbook: R = 20 egocentric waypoints every 2 m over the next 40 m of the route.
ROADBOOK_HORIZON_M = 40.0
ROADBOOK_STEP_M = 2.0
# Largest |x| and |y|, metres, of a world position in an observation (gnss_pose, nav_route,
# turns). The world frame is a drive's east-north tangent plane at an origin on or near its route
# (``route.geo``: by default the route's first point), so 1000 km either way holds any drive; it
# keeps the roadbook's squared distances far from float64 overflow (1e300 m gives NaN waypoints).
WORLD_EXTENT_M = 1e6


@dataclasses.dataclass(frozen=True)
class InputSpec:
    """How a policy's model inputs are made: stored with every checkpoint and bundle.

    Attributes:
      num_frames: T frames per decision (history + newest).
      frame_stride: decisions between consecutive frames.
      decision_dt_s: seconds between decisions (0.5 at 2 Hz).
      image_size: (H, W) pixels of the model's images.
      azimuths: (C_obs,) azimuths, radians CCW, of the observation's cameras in their order.
      num_cameras: C of the model (>= C_obs; the rest are padded and masked).
      max_tokens: L of the roadbook instruction.
      instruction: the instruction's form (``route.roadbook.INSTRUCTIONS``): "roadbook", the
        paper's text of the waypoints and the next-turn cue, or "turn_cue", the cue alone (the
        model then reads the waypoints only as numbers, ``roadbook_token``).
      roadbook_horizon_m, roadbook_step_m: the roadbook's extent and waypoint spacing, metres.
      roadbook_token: whether the model reads the roadbook's waypoints (``roadbook``) besides its text.
      num_waypoints: N waypoints of the trajectory.
      trajectory_scale: (3,) scales (x m, y m, yaw rad) of the model's normalised trajectory at its
        last waypoint (``waypoint_scales``).
      chat_format: ``text.chat`` format wrapping the instruction (its suffix follows the roadbook
        text; the prefix is part of the model).
      scene_scale: (F,) divisors of the model's scene input (``scene``: the simulator's
        privileged scene features, ``sim.scene``; the oracle-perception diagnostic); () for none.
      grey_cameras: every image is replaced by mid-grey before the model sees it (the diagnostic
        greys the cameras, in training and when driving).
      trajectory_kind: what the trajectory means; "timed": waypoint i is the pose i decisions
        (i x ``decision_dt_s``) ahead, executed by ``sim.env.track_motion``.
    """

    num_frames: int
    frame_stride: int
    decision_dt_s: float
    image_size: tuple[int, int]
    azimuths: tuple[float, ...]
    num_cameras: int
    max_tokens: int
    roadbook_horizon_m: float
    roadbook_step_m: float
    roadbook_token: bool
    num_waypoints: int
    trajectory_scale: tuple[float, float, float]
    chat_format: str = "none"
    instruction: str = "roadbook"
    scene_scale: tuple[float, ...] = ()
    grey_cameras: bool = False
    trajectory_kind: str = TRAJECTORY_KIND

    def __post_init__(self):
        chat.get(self.chat_format)
        instruction_template(self.instruction)
        if self.instruction == "turn_cue" and not self.roadbook_token:
            raise ValueError("InputSpec.instruction 'turn_cue' writes no waypoints, so the model must read them "
                             "as numbers: expected roadbook_token=True (a model with roadbook_waypoints > 0)")
        if self.trajectory_kind != TRAJECTORY_KIND:
            raise ValueError(f"InputSpec.trajectory_kind: expected {TRAJECTORY_KIND!r} (waypoint i the pose i "
                             f"decisions ahead), got {self.trajectory_kind!r}")
        object.__setattr__(self, "scene_scale", tuple(float(s) for s in self.scene_scale))
        if any(not s > 0 for s in self.scene_scale):
            raise ValueError(f"InputSpec.scene_scale: expected positive divisors, got {self.scene_scale}")
        object.__setattr__(self, "image_size", tuple(int(s) for s in self.image_size))
        object.__setattr__(self, "azimuths", tuple(float(a) for a in self.azimuths))
        object.__setattr__(self, "trajectory_scale", tuple(float(s) for s in self.trajectory_scale))
        for name in ("num_frames", "frame_stride", "num_cameras", "max_tokens", "num_waypoints"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"InputSpec.{name}: expected >= 1, got {getattr(self, name)}")
        if len(self.image_size) != 2 or min(self.image_size) < 1:
            raise ValueError(f"InputSpec.image_size: expected (H, W) >= 1, got {self.image_size}")
        if not 1 <= len(self.azimuths) <= self.num_cameras:
            raise ValueError(f"InputSpec.azimuths: expected 1..{self.num_cameras} cameras, got {len(self.azimuths)}")
        if len(self.trajectory_scale) != 3 or min(self.trajectory_scale) <= 0:
            raise ValueError(f"InputSpec.trajectory_scale: expected 3 positive scales, got {self.trajectory_scale}")
        if not (self.decision_dt_s > 0 and self.roadbook_horizon_m > 0 and self.roadbook_step_m > 0):
            raise ValueError("InputSpec.decision_dt_s, roadbook_horizon_m, roadbook_step_m: expected > 0, got "
                             f"{self.decision_dt_s}, {self.roadbook_horizon_m}, {self.roadbook_step_m}")

    @property
    def num_roadbook_waypoints(self) -> int:
        """R waypoints of the roadbook (horizon / step)."""
        return int(round(self.roadbook_horizon_m / self.roadbook_step_m))

    @property
    def scene_features(self) -> int:
        """F of the model's scene input (0: it has none)."""
        return len(self.scene_scale)

    @property
    def model_keys(self) -> tuple[str, ...]:
        """Names of the model inputs, in a fixed order."""
        return INPUT_KEYS + ((ROADBOOK_KEY,) if self.roadbook_token else ()) + (
            (SCENE_KEY,) if self.scene_features else ())

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> InputSpec:
        """Inverse of ``to_dict``; unknown or missing keys are a ``ValueError`` naming them."""
        fields = {f.name for f in dataclasses.fields(cls)}
        if "trajectory_kind" not in data:
            raise ValueError("input spec: no trajectory_kind; the policy was trained on one-decision arc labels "
                             f"(before timed trajectories), which are not executed as {TRAJECTORY_KIND!r} "
                             "trajectories: train it again on data collected now")
        data = {"chat_format": "none", "instruction": "roadbook", "scene_scale": (), "grey_cameras": False, **data}
        unknown, missing = sorted(set(data) - fields), sorted(fields - set(data))
        if unknown or missing:
            raise ValueError(f"input spec: unknown keys {unknown}, missing keys {missing}")
        return cls(**data)

    def input_shapes(self, batch: int) -> dict[str, tuple[tuple[int, ...], str]]:
        """Model input name -> (shape, dtype name) for a batch of ``batch`` decisions."""
        t, c, (h, w) = self.num_frames, self.num_cameras, self.image_size
        shapes = {"images": ((batch, t, c, h, w, 3), "uint8"), "frame_mask": ((batch, t), "bool"),
                  "frame_time": ((batch, t), "float32"), "azimuth": ((batch, c), "float32"),
                  "camera_mask": ((batch, c), "bool"), "tokens": ((batch, self.max_tokens), "int32"),
                  "token_mask": ((batch, self.max_tokens), "bool")}
        if self.roadbook_token:
            shapes[ROADBOOK_KEY] = ((batch, self.num_roadbook_waypoints, 2), "float32")
        if self.scene_features:
            shapes[SCENE_KEY] = ((batch, self.scene_features), "float32")
        return shapes


# ----------------------------------------------------------------------------- pure pieces

def waypoint_scales(scale: Sequence[float], num_waypoints: int) -> np.ndarray:
    """(N, 3) float32 divisors of a timed trajectory's waypoints: ``scale`` (3,) (x m, y m, yaw
    rad) is the last waypoint's, waypoint i's ``scale * i / N`` (``models.heads.waypoint_scales``,
    the model's side of the same rule)."""
    growth = np.arange(1, num_waypoints + 1, dtype=np.float32) / num_waypoints
    return (growth[:, None] * np.asarray(scale, np.float32)).astype(np.float32)


def window_steps(t: int, num_frames: int, stride: int) -> tuple[np.ndarray, np.ndarray]:
    """Steps of the frame window ending at step t (oldest first, (T,) int, clipped at 0) and
    which of them exist ((T,) bool: step >= 0)."""
    steps = t - stride * np.arange(num_frames - 1, -1, -1)
    return np.maximum(steps, 0), steps >= 0


def nominal_frame_times(num_frames: int, stride: int, decision_dt_s: float) -> np.ndarray:
    """(T,) float32 seconds of the window's frames relative to the newest: -(T-1-j)·stride·dt."""
    return (-(num_frames - 1 - np.arange(num_frames)) * stride * decision_dt_s).astype(np.float32)


def frame_times(nominal: np.ndarray, capture_times: np.ndarray, frame_mask: np.ndarray) -> np.ndarray:
    """(T,) float32 seconds of the window's frames relative to the newest, for training samples
    (``data.pipeline``: recorded ``time_s``) and deployed policies alike: a frame that exists and
    whose capture time and the newest frame's are both known is at ``float32(time - newest_time)``
    (a float64 difference), any other at its nominal time. Capture times on the robot's
    clock give a recorded drive's numbers bit for bit when its ``time_s`` are those readings less
    the first and the readings lie within a factor 2 of each other (an epoch or uptime clock): the
    subtractions are then exact (Sterbenz).

    Args:
      nominal: (T,) float32 nominal seconds (``nominal_frame_times``).
      capture_times: (T,) float64 seconds on any one clock, oldest first; NaN where unknown.
      frame_mask: (T,) bool, which frames exist.
    """
    capture_times = np.asarray(capture_times, np.float64)
    known = np.asarray(frame_mask, bool) & np.isfinite(capture_times) & np.isfinite(capture_times[-1])
    return np.where(known, (capture_times - capture_times[-1]).astype(np.float32), nominal).astype(np.float32)


def resize_images(images: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(..., h, w, 3) uint8 -> (..., H, W, 3) with area interpolation (identity when equal)."""
    if images.shape[-3:-1] == tuple(size):
        return images
    flat = images.reshape(-1, *images.shape[-3:])
    out = np.stack([cv2.resize(im, (size[1], size[0]), interpolation=cv2.INTER_AREA) for im in flat])
    return out.reshape(*images.shape[:-3], *size, 3)


def camera_inputs(azimuths: Sequence[float], num_cameras: int) -> tuple[np.ndarray, np.ndarray]:
    """(azimuth (C,) float32 radians, camera_mask (C,) bool) of cameras padded to the model's C."""
    if len(azimuths) > num_cameras:
        raise ValueError(f"cameras: the model takes at most {num_cameras}, got {len(azimuths)}")
    azimuth = np.zeros((num_cameras,), np.float32)
    azimuth[:len(azimuths)] = azimuths
    return azimuth, np.arange(num_cameras) < len(azimuths)


def pad_tokens(ids: Sequence[int], length: int, pad_id: int) -> tuple[np.ndarray, np.ndarray]:
    """Right-pad (or truncate) ids to `length`: (tokens (L,) int32, mask (L,) bool)."""
    ids = list(ids)[:length]
    tokens = np.full((length,), pad_id, np.int32)
    tokens[:len(ids)] = ids
    return tokens, np.arange(length) < len(ids)


def longest_turn_cue_tokens(tokenizer: Tokenizer, chat_format: str = "none", horizon_m: float = 40.0) -> int:
    """Tokens of the longest "turn_cue" instruction with its chat suffix: a turn within the
    horizon with the destination (both cues are written only when the destination lies within
    ``horizon_m``, so neither distance has more digits than the horizon's), or a turn alone as
    far as 99,999 m."""
    template, suffix = instruction_template("turn_cue"), chat.get(chat_format).suffix
    near = int(horizon_m)
    texts = [template.render(np.zeros((0, 2)), NextTurn(direction, distance), destination)
             for direction in DIRECTIONS for distance, destination in ((near, float(near)), (99_999, None))]
    return max(len(tokenizer.encode(text + suffix)) for text in texts)


def roadbook_inputs(route_xy: np.ndarray, pose: np.ndarray, tokenizer: Tokenizer, *, max_tokens: int,
                    horizon_m: float, step_m: float, turns=None, chat_format: str = "none",
                    instruction: str = "roadbook") -> dict[str, np.ndarray]:
    """The roadbook's model inputs at `pose` (3,) on the world route `route_xy` (M, 2) metres.

    Returns tokens (L,) int32 / token_mask (L,) bool (the instruction text of form `instruction`
    and the chat format's suffix, right-padded) and roadbook (R, 2) float32 egocentric waypoints,
    metres. `turns`: as `make_roadbook` (None: corner detection on the route).
    """
    roadbook = make_roadbook(route_xy, pose, horizon_m=horizon_m, step_m=step_m, turns=turns,
                             template=instruction_template(instruction))
    ids = tokenizer.encode(roadbook.text + chat.get(chat_format).suffix)
    if len(ids) > max_tokens:
        logging.warning("roadbook of %d tokens truncated to max_tokens=%d: %r", len(ids), max_tokens,
                        roadbook.text)
    tokens, token_mask = pad_tokens(ids, max_tokens, tokenizer.pad_id)
    return {"tokens": tokens, "token_mask": token_mask, ROADBOOK_KEY: roadbook.waypoints.astype(np.float32)}


# ----------------------------------------------------------------------------- a policy's inputs

def observation_arrays(observation, num_cameras: int) -> dict[str, np.ndarray]:
    """The numpy arrays of an observation batch (attributes or mapping keys, see the module doc),
    checked: a field that is missing, of the wrong shape or out of its physical range is a
    ``ValueError`` starting ``observation.<field>:`` and saying what was expected. World x, y
    (gnss_pose, nav_route, turns other than their NaN padding) are finite metres within
    ``WORLD_EXTENT_M`` of the frame's origin on each axis; yaw, image_time and the turns'
    directions finite; nav_route_len a whole number of points from 2 to the M nav_route holds, of
    which at least 2 are distinct (``geometry.distinct_points``)."""
    get = observation.get if isinstance(observation, Mapping) else lambda k: getattr(observation, k, None)
    arrays = {}
    for key in OBSERVATION_KEYS:
        value = get(key)
        if value is None:
            raise ValueError(f"observation.{key}: missing (expected fields {OBSERVATION_KEYS})")
        try:
            arrays[key] = np.asarray(value)
        except (TypeError, ValueError):
            raise ValueError(f"observation.{key}: expected an array of numbers, got a ragged or mixed "
                             f"{type(value).__name__}") from None
    images = arrays["images"]
    if (images.ndim != 5 or images.shape[1] != num_cameras or images.shape[-1] != 3 or images.dtype != np.uint8
            or min(images.shape[2:4]) < 1):
        raise ValueError(f"observation.images: expected (B, {num_cameras}, H, W, 3) uint8, "
                         f"got {images.shape} {images.dtype}")
    b = images.shape[0]
    for key in ("gnss_pose", "nav_route", "nav_route_len"):
        if arrays[key].dtype.kind not in "biuf":
            raise ValueError(f"observation.{key}: expected numbers, got an array of dtype {arrays[key].dtype}")
    expected = {"gnss_pose": (b, 3), "nav_route_len": (b,)}
    for key, shape in expected.items():
        if arrays[key].shape != shape:
            raise ValueError(f"observation.{key}: expected shape {shape}, got {arrays[key].shape}")
    route = arrays["nav_route"]
    if route.ndim != 3 or route.shape[0] != b or route.shape[2] != 2 or route.shape[1] < 2:
        raise ValueError(f"observation.nav_route: expected ({b}, M >= 2, 2) metres, got {route.shape}")
    _check_world_points("gnss_pose", "x, y", arrays["gnss_pose"][:, :2])
    _check_finite("gnss_pose", "yaw", "radians", arrays["gnss_pose"][:, 2], "gnss_pose[{}, 2]")
    _check_world_points("nav_route", "points", route)
    _check_route_lengths(route, arrays["nav_route_len"])
    turns = get(TURNS_KEY)
    if turns is not None:
        try:
            turns = np.asarray(turns, np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"observation.turns: expected ({b}, K, 3) numbers, got a {type(turns).__name__} "
                             "that does not convert to them") from None
        if turns.ndim != 3 or turns.shape[0] != b or turns.shape[2] != 3:
            raise ValueError(f"observation.turns: expected ({b}, K, 3) x, y metres and +1 / -1, got {turns.shape}")
        padding = np.isnan(turns[..., 0]) & np.isnan(turns[..., 1])
        _check_world_points(TURNS_KEY, "x, y of a turn (rows with NaN x, y are padding)",
                            np.where(padding[..., None], 0.0, turns[..., :2]))
        _check_finite(TURNS_KEY, "direction", "(+1 left, -1 right, 0 none)", np.where(padding, 0.0, turns[..., 2]),
                      "turns[{}, {}, 2]")
        arrays[TURNS_KEY] = turns
    image_time = get(IMAGE_TIME_KEY)
    if image_time is not None:
        arrays[IMAGE_TIME_KEY] = _checked_image_time(image_time, b)
    scene = get(SCENE_KEY)
    if scene is not None:
        scene = np.asarray(scene)
        if scene.ndim != 2 or scene.shape[0] != b or scene.dtype.kind != "f":
            raise ValueError(f"observation.{SCENE_KEY}: expected ({b}, F) float scene features, got "
                             f"{scene.shape} {scene.dtype}")
        arrays[SCENE_KEY] = scene
    return arrays


def _check_world_points(key: str, what: str, points: np.ndarray) -> None:
    """A ``ValueError`` naming ``observation.<key>`` unless every world position of ``points``
    (..., 2) x, y metres is finite with |x|, |y| <= ``WORLD_EXTENT_M``."""
    outside = ~np.all(np.abs(points.astype(np.float64)) <= WORLD_EXTENT_M, axis=-1)
    if np.any(outside):
        index = tuple(int(i) for i in np.argwhere(outside)[0])
        raise ValueError(f"observation.{key}: {what} must be finite world metres, |x| and |y| at most "
                         f"{WORLD_EXTENT_M:,.0f} m from the frame's origin, got {points[index].tolist()} at "
                         f"{key}{list(index)}")


def _check_finite(key: str, what: str, unit: str, values: np.ndarray, where: str) -> None:
    """A ``ValueError`` naming ``observation.<key>`` unless every one of ``values`` is finite;
    ``where``: the format of the first bad value's place, given its index."""
    bad = np.argwhere(~np.isfinite(values.astype(np.float64)))
    if len(bad):
        index = tuple(int(i) for i in bad[0])
        raise ValueError(f"observation.{key}: {what} must be finite {unit}, got {float(values[index])!r} at "
                         f"{where.format(*index)}")


def _check_route_lengths(route: np.ndarray, lengths: np.ndarray) -> None:
    """A ``ValueError`` naming the field unless each route of ``route`` (B, M, 2) metres has a
    length ``lengths`` (B,) that is a whole number of points from 2 to M, at least 2 of them
    distinct."""
    points = route.shape[1]
    for b, n in enumerate(lengths.tolist()):
        if not (math.isfinite(n) and n == int(n) and 2 <= n <= points):
            raise ValueError(f"observation.nav_route_len: expected a whole number of route points from 2 to "
                             f"{points} (the points nav_route holds), got {n!r} at nav_route_len[{b}]")
        if len(geometry.distinct_points(route[b, :int(n)])) < 2:
            raise ValueError(f"observation.nav_route: expected at least 2 distinct points among its first {int(n)} "
                             f"(nav_route_len), got {int(n)} that coincide at {route[b, 0].tolist()} in "
                             f"nav_route[{b}]")


def _checked_image_time(value, batch: int) -> np.ndarray:
    """``image_time`` of an observation as (B,) float64 seconds; anything but ``batch`` finite
    floats is a ``ValueError`` naming the field."""
    try:
        times = np.asarray(value)
    except (TypeError, ValueError):
        raise ValueError(f"observation.{IMAGE_TIME_KEY}: expected ({batch},) float seconds, got a ragged or "
                         f"mixed {type(value).__name__}") from None
    if times.dtype.kind != "f" or times.shape != (batch,):
        raise ValueError(f"observation.{IMAGE_TIME_KEY}: expected ({batch},) float seconds, "
                         f"got {times.shape} {times.dtype}")
    _check_finite(IMAGE_TIME_KEY, "capture times", "seconds", times, IMAGE_TIME_KEY + "[{}]")
    return times.astype(np.float64)


def turn_rows(turns: Sequence[Turn] | None) -> list[list[float]] | None:
    """The ``keys.TURNS_KEY`` rows (K, 3) of the navigation app's turns: x, y metres, +1 left /
    -1 right (``app_turns`` reads them back); None when there are none."""
    return [[*map(float, t.position_xy), 1.0 if t.direction == "left" else -1.0] for t in turns] if turns else None


def app_turns(rows: np.ndarray) -> list[Turn] | None:
    """The ``Turn`` list of one episode's ``turns`` rows (K, 3) (NaN rows skipped); None if empty."""
    turns = [Turn("left" if d > 0 else "right", position_xy=(float(x), float(y)))
             for x, y, d in rows if np.isfinite(x) and np.isfinite(y) and d != 0]
    return turns or None


class CameraHistory:
    """The last (T-1)·stride + 1 decisions' camera images of a batch of episodes and their capture
    times (numpy, host side: the compiled act stays stateless). ``push`` adds the newest frame;
    ``window`` gives the model's T frames and their mask, as ``window_steps`` picks them in
    training, ``window_times`` their capture times.

    Attributes:
      images: (B, span, C_obs, H, W, 3) uint8, oldest first (None before the first push or reset).
      times: (B, span) float64 capture seconds of those frames on the robot's clock, NaN unknown.
      seen: (B,) int frames pushed since each episode's start.
    """

    def __init__(self, spec: InputSpec):
        self.spec = spec
        self.span = (spec.num_frames - 1) * spec.frame_stride + 1
        self.images: np.ndarray | None = None
        self.times: np.ndarray | None = None
        self.seen = np.zeros((0,), np.int64)

    def reset(self, batch_size: int) -> None:
        """Forgets everything: new episodes in all ``batch_size`` slots."""
        h, w = self.spec.image_size
        self.images = np.zeros((batch_size, self.span, len(self.spec.azimuths), h, w, 3), np.uint8)
        self.times = np.full((batch_size, self.span), np.nan)
        self.seen = np.zeros((batch_size,), np.int64)

    def pushed(self, images: np.ndarray, times: np.ndarray | None = None) -> CameraHistory:
        """A new history: this one with the newest frame (B, C_obs, h, w, 3) uint8 of every
        episode added (resized to (H, W)), captured at ``times`` (B,) seconds on the robot's clock
        (None: unknown, NaN); this one is left as it is."""
        after = CameraHistory(self.spec)
        if self.images is None or self.images.shape[0] != images.shape[0]:
            after.reset(images.shape[0])
        else:
            after.images, after.times, after.seen = self.images, self.times, self.seen
        after.images = np.roll(after.images, -1, axis=1)
        after.images[:, -1] = resize_images(images, self.spec.image_size)
        after.times = np.roll(after.times, -1, axis=1)
        after.times[:, -1] = np.nan if times is None else times
        after.seen = after.seen + 1
        return after

    def assign(self, other: CameraHistory) -> None:
        """Takes the frames and times of ``other`` (a ``pushed`` history of this one)."""
        self.images, self.times, self.seen = other.images, other.times, other.seen

    def push(self, images: np.ndarray, times: np.ndarray | None = None) -> None:
        """Adds the newest frame (B, C_obs, h, w, 3) uint8 of every episode (resized to (H, W)),
        captured at ``times`` (B,) seconds (None: unknown)."""
        self.assign(self.pushed(images, times))

    def _window_slots(self) -> tuple[np.ndarray, np.ndarray]:
        """(slot (B, T) int in the history of each window frame, frame_mask (B, T) bool)."""
        spec = self.spec
        slots, masks = [], []
        for seen in self.seen:
            newest = int(seen) - 1
            steps, valid = window_steps(newest, spec.num_frames, spec.frame_stride)
            slots.append(np.clip(self.span - 1 - (newest - steps), 0, self.span - 1))
            masks.append(valid)
        return np.stack(slots), np.stack(masks)

    def window(self) -> tuple[np.ndarray, np.ndarray]:
        """(images (B, T, C_obs, H, W, 3) uint8, frame_mask (B, T) bool) ending at the newest frame."""
        slots, mask = self._window_slots()
        picked = np.take_along_axis(self.images, slots[:, :, None, None, None, None], axis=1)
        return np.where(mask[:, :, None, None, None, None], picked, 0).astype(np.uint8), mask

    def window_times(self) -> np.ndarray:
        """(B, T) float64 capture seconds of ``window``'s frames; NaN where unknown or not a frame."""
        slots, mask = self._window_slots()
        return np.where(mask, np.take_along_axis(self.times, slots, axis=1), np.nan)


def model_inputs(spec: InputSpec, tokenizer: Tokenizer, *, images: np.ndarray, frame_mask: np.ndarray,
                 frame_time: np.ndarray, azimuths: Sequence[float], pose: np.ndarray, route_xy: np.ndarray,
                 turns: list[Turn] | None = None, scene: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """One decision's model inputs (``spec.model_keys``, no batch axis): the function training
    samples (``data.pipeline``) and every deployed policy (``policy_inputs``) build them with.

    Args:
      images: (T, C_obs, h, w, 3) uint8 frames of the window, oldest first, any h, w (resized to
        ``spec.image_size``); frames that do not exist are zeros.
      frame_mask: (T,) bool, which frames exist.
      frame_time: (T,) seconds of each frame relative to the newest.
      azimuths: (C_obs,) radians CCW from the heading of the cameras (padded to ``spec.num_cameras``).
      pose: (3,) world x, y metres, yaw radians at which the roadbook is made (the GNSS pose).
      route_xy: (M, 2) world metres, the route the roadbook follows.
      turns: the navigation app's turns; None: corner detection on the route.
      scene: (F,) the simulator's scene features (``sim.scene``), when ``spec.scene_features``;
        the model reads them divided by ``spec.scene_scale``.
    """
    t, c = spec.num_frames, spec.num_cameras
    images = np.asarray(images)
    if images.shape[0] != t or images.shape[1] != len(azimuths) or images.dtype != np.uint8:
        raise ValueError(f"images: expected ({t}, {len(azimuths)}, h, w, 3) uint8 frames, "
                         f"got {images.shape} {images.dtype}")
    padded = np.zeros((t, c, *spec.image_size, 3), np.uint8)
    padded[:, :len(azimuths)] = GREY if spec.grey_cameras else resize_images(images, spec.image_size)
    azimuth, camera_mask = camera_inputs(azimuths, c)
    roadbook = roadbook_inputs(np.asarray(route_xy, np.float64), np.asarray(pose, np.float64), tokenizer,
                               max_tokens=spec.max_tokens, horizon_m=spec.roadbook_horizon_m,
                               step_m=spec.roadbook_step_m, turns=turns, chat_format=spec.chat_format,
                               instruction=spec.instruction)
    inputs = {"images": padded, "frame_mask": np.asarray(frame_mask, bool),
              "frame_time": np.asarray(frame_time, np.float32), "azimuth": azimuth, "camera_mask": camera_mask,
              **roadbook}
    if spec.scene_features:
        inputs[SCENE_KEY] = scene_input(spec, scene)
    return {k: inputs[k] for k in spec.model_keys}


def scene_input(spec: InputSpec, scene) -> np.ndarray:
    """The model's ``scene`` input (F,) float32: the scene features divided by their scales."""
    values = None if scene is None else np.asarray(scene, np.float32)
    if values is None or values.shape != (spec.scene_features,) or not np.all(np.isfinite(values)):
        got = "none" if values is None else f"{values.shape} {values.dtype}"
        raise ValueError(f"scene: expected ({spec.scene_features},) finite scene features (the simulator's, "
                         f"sim.scene) for a policy with scene_features, got {got}")
    return values / np.asarray(spec.scene_scale, np.float32)


def policy_inputs(spec: InputSpec, tokenizer: Tokenizer, history: CameraHistory,
                  arrays: Mapping[str, np.ndarray], rows: Sequence[int] | None = None) -> dict[str, np.ndarray]:
    """The model inputs (``spec.model_keys``, batch first) of a decision: ``model_inputs`` of each
    episode's history window (the newest frame already pushed; frames at their capture times
    relative to the newest where the history has them, else nominal: ``frame_times``), the
    roadbook of its nav-app route at its GNSS pose, and its scene features when it has them.
    ``rows``: the batch rows to build, in this order (None: all)."""
    images, frame_mask = history.window()
    nominal = nominal_frame_times(spec.num_frames, spec.frame_stride, spec.decision_dt_s)
    capture_times = history.window_times()
    turns, scene = arrays.get(TURNS_KEY), arrays.get(SCENE_KEY)
    routes, lengths, poses = arrays["nav_route"], arrays["nav_route_len"], arrays["gnss_pose"]
    built = [model_inputs(spec, tokenizer, images=images[b], frame_mask=frame_mask[b],
                          frame_time=frame_times(nominal, capture_times[b], frame_mask[b]),
                          azimuths=spec.azimuths, pose=poses[b], route_xy=routes[b][: int(lengths[b])],
                          turns=None if turns is None else app_turns(turns[b]),
                          scene=None if scene is None else scene[b])
             for b in (range(len(routes)) if rows is None else rows)]
    if not built:
        shapes = spec.input_shapes(0)
        return {k: np.zeros(shapes[k][0], shapes[k][1]) for k in spec.model_keys}
    return {k: np.stack([row[k] for row in built]) for k in spec.model_keys}


def next_inputs(spec: InputSpec, tokenizer: Tokenizer, history: CameraHistory, observation, *,
                batch_size: int | None = None, rows: Sequence[int] | None = None,
                ) -> tuple[dict[str, np.ndarray], CameraHistory]:
    """One decision's model inputs and the camera history they were made with, ``history`` with
    the observation's newest frames pushed; ``history`` itself is not touched, so a request that
    fails here or later leaves it as it was (``history.assign`` the returned one once the decision
    is made). The observation is checked first (``observation_arrays``; with ``batch_size``, also
    its batch); its ``image_time`` (B,) seconds, when given, are the new frames' capture times.
    ``rows``: the batch rows whose inputs are built (None: all; every row's frames are pushed)."""
    arrays = observation_arrays(observation, len(spec.azimuths))
    if batch_size is not None and len(arrays["images"]) != batch_size:
        raise ValueError(f"observation.images: expected a batch of {batch_size}, got {len(arrays['images'])}")
    after = history.pushed(arrays["images"], arrays.get(IMAGE_TIME_KEY))
    return policy_inputs(spec, tokenizer, after, arrays, rows), after


def decision_inputs(spec: InputSpec, tokenizer: Tokenizer, history: CameraHistory, observation, *,
                    batch_size: int | None = None, rows: Sequence[int] | None = None) -> dict[str, np.ndarray]:
    """One decision's model inputs (``next_inputs``, of ``rows``), its frames then pushed onto
    ``history``: a bad observation raises before the history changes."""
    inputs, after = next_inputs(spec, tokenizer, history, observation, batch_size=batch_size, rows=rows)
    history.assign(after)
    return inputs
