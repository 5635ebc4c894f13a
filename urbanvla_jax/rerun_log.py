"""A drive, an evaluation or a scene as a Rerun recording: an ``.rrd`` file to open and scrub with
the Rerun viewer (``rerun FILE.rrd``). Written by ``replay --rerun``, ``evaluate --rerun`` and
``sim.show --rerun`` (``docs/rerun.md``); nothing is served and no viewer is started.

Entity layout of one drive (an evaluation puts each episode's under ``episode_SEED/``)::

    world                         view coordinates: x east, y north, z up (metres)
    world/map                     the simulator's city as a textured ground plane (static; simulator only)
    world/reference_route         LineStrips3D, the route to follow (static)
    world/nav_route               LineStrips3D, the nav-app route the policy is given (static)
    world/robot                   Boxes3D, the robot's footprint at its pose
    world/robot/heading           Arrows3D, 1 m along its heading
    world/gnss                    Points3D, the GNSS pose the policy is given (cleared without a fix)
    world/roadbook                Points3D, the roadbook's waypoints the model reads
    world/driven_path             LineStrips3D, the poses driven so far
    world/trajectory/predicted    LineStrips3D, the policy's trajectory from the robot's pose
    world/trajectory/executed     LineStrips3D, the trajectory the robot executed (cleared on a stop)
    world/pedestrians             Points3D, SocialNav's pedestrians (simulator only)
    cameras/<name>                EncodedImage (JPEG), one per camera: front, left, right, rear
    events/stop                   TextLog, why the robot was stopped instead
    events/late                   TextLog, a reply that came after its decision (discarded)
    events/takeover               TextLog, the operator had taken over
    events/contact                TextLog, what the robot touched
    events/end                    TextLog, how the episode ended

Every entity but the static ones is logged once a decision on two timelines: ``decision``
(a sequence: decisions before it) and ``time`` (a duration: seconds since the episode began;
a drive's capture times, the simulator's decision period). The roadbook is the one the model
reads (``route.roadbook.make_roadbook`` of the nav route at the GNSS pose, egocentric) drawn
from the robot's pose, as are the trajectories (egocentric x forward, y left): where the GNSS
pose is off, the roadbook lies off the route as the model saw it.

The ``rerun`` extra (``pip install -e '.[rerun]'``) is optional: the commands import this
module without it, and ``require`` names it when ``--rerun`` is asked for.
"""
from __future__ import annotations

import errno
import math
import os
from collections.abc import Sequence

import jax
import numpy as np

from urbanvla_jax import geometry, viz
from urbanvla_jax.policy.transforms import ROADBOOK_HORIZON_M, ROADBOOK_STEP_M, app_turns
from urbanvla_jax.route.roadbook import make_roadbook
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import rollout as rollout_lib
from urbanvla_jax.sim.world import World

try:
    import rerun as rr
    import rerun.blueprint as rrb
except ImportError:    # the optional 'rerun' extra: the commands import this module without it (``require``)
    rr = rrb = None

EXTRA = "rerun"
MISSING = f"--rerun needs the '{EXTRA}' extra: pip install -e '.[{EXTRA}]'"
APPLICATION_ID = "urbanvla_jax"
DECISION, TIME = "decision", "time"          # the timelines

WORLD, CAMERAS, EVENTS = "world", "cameras", "events"
MAP = "world/map"
REFERENCE_ROUTE, NAV_ROUTE = "world/reference_route", "world/nav_route"
ROBOT, HEADING, GNSS = "world/robot", "world/robot/heading", "world/gnss"
ROADBOOK, DRIVEN_PATH, PEDESTRIANS = "world/roadbook", "world/driven_path", "world/pedestrians"
PREDICTED, EXECUTED = "world/trajectory/predicted", "world/trajectory/executed"
STOP, LATE, TAKEOVER, CONTACT, END = "events/stop", "events/late", "events/takeover", "events/contact", "events/end"

JPEG_QUALITY = 85
MAP_PX = 512                    # longer side of the simulator's ground texture
ROBOT_HEIGHT_M = 0.8            # height of the footprint's box
ROUTE_RADIUS_M, PATH_RADIUS_M, POINT_RADIUS_M = 0.15, 0.1, 0.25
ROADBOOK_RGB, GNSS_RGB = (0, 190, 210), (120, 120, 120)
PREDICTED_RGB, EXECUTED_RGB = (210, 40, 200), (30, 90, 230)
LINE_Z_M = 0.05                 # lines lie just above the ground


class MissingExtraError(ValueError):
    """``--rerun`` was asked for without the ``rerun`` extra installed (one line: ``cli.run``)."""


def require() -> None:
    """``MissingExtraError`` naming the extra when ``rerun`` is not installed."""
    if rr is None:
        raise MissingExtraError(MISSING)


def episode_prefix(seed: int) -> str:
    """The entity path under which an evaluation logs the episode of ``seed``."""
    return f"episode_{int(seed):06d}"


def roadbook_extent(spec) -> tuple[float, float]:
    """(horizon, step) metres of the roadbook a policy reads by its ``policy.transforms.InputSpec``;
    the paper's (40 m every 2 m) for ``spec`` None (a policy that reads none)."""
    if spec is None:
        return ROADBOOK_HORIZON_M, ROADBOOK_STEP_M
    return float(spec.roadbook_horizon_m), float(spec.roadbook_step_m)


def _path(prefix: str, entity: str) -> str:
    return f"{prefix}/{entity}" if prefix else entity


def _xyz(xy, z: float = LINE_Z_M) -> np.ndarray:
    """(N, 2) world metres -> (N, 3) at height ``z``."""
    xy = np.asarray(xy, np.float32).reshape(-1, 2)
    return np.concatenate([xy, np.full((len(xy), 1), z, np.float32)], 1)


def _finite(pose) -> bool:
    return pose is not None and bool(np.all(np.isfinite(pose)))


def drive_view(prefix: str, camera_names: Sequence[str], name: str | None = None):
    """The viewer layout of one drive: the world, the cameras in a grid and the events."""
    cameras = [rrb.Spatial2DView(origin=_path(prefix, f"{CAMERAS}/{c}"), name=c) for c in camera_names]
    return rrb.Horizontal(
        rrb.Spatial3DView(origin=_path(prefix, WORLD), name="world"),
        rrb.Vertical(rrb.Grid(*cameras), rrb.TextLogView(origin=_path(prefix, EVENTS), name="events")),
        column_shares=[3, 2], name=name)


def open_recording(path: str, name: str, blueprint) -> rr.RecordingStream:
    """A Rerun recording stream written to the file ``path`` (``.rrd``; its folder is made), laid
    out in the viewer as ``blueprint``; the file is complete once the stream is disconnected."""
    require()
    if os.path.isdir(path):
        raise IsADirectoryError(errno.EISDIR, "is a directory; expected the path of an .rrd file", path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    stream = rr.RecordingStream(APPLICATION_ID)
    try:
        stream.save(path, default_blueprint=rrb.Blueprint(blueprint))
    except RuntimeError as e:
        raise OSError(errno.EIO, f"cannot write the recording ({e})", path) from e
    stream.set_log_time_enabled(False)
    stream.send_recording_name(name)
    return stream


class DriveLog:
    """One drive logged into ``stream`` under ``prefix`` ('' for the recording's root).

    reference_route, nav_route: (M, 2) world metres; turns: the nav app's (``route.roadbook.Turn``),
    None: corners detected on the route (the roadbook's sources); camera_names: the cameras of the
    (C, H, W, 3) frames; footprint_m: (length, width) metres of the robot; roadbook_m: (horizon,
    step) metres of the roadbook the policy reads; world: the simulator's city, or None;
    trajectories: the trajectory entities the source has (``EXECUTED``, ``PREDICTED``: a drive
    replayed without a policy has no policy's trajectory, a scene neither).
    """

    def __init__(self, stream: rr.RecordingStream, *, reference_route, nav_route, camera_names: Sequence[str],
                 prefix: str = "", turns=None, footprint_m=(viz.AGENT_LENGTH_M, viz.AGENT_WIDTH_M),
                 roadbook_m=(ROADBOOK_HORIZON_M, ROADBOOK_STEP_M), world: World | None = None,
                 trajectories: Sequence[str] = (EXECUTED, PREDICTED)):
        self.stream, self.prefix, self.camera_names = stream, prefix, tuple(camera_names)
        self.trajectories = tuple(trajectories)
        self.nav_route, self.turns = np.asarray(nav_route, np.float64), turns
        self.footprint_m, self.roadbook_m = tuple(map(float, footprint_m)), tuple(map(float, roadbook_m))
        self.driven: list[np.ndarray] = []
        self._log(WORLD, rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        self._log(REFERENCE_ROUTE, rr.LineStrips3D([_xyz(reference_route)], radii=ROUTE_RADIUS_M,
                                                   colors=viz.REFERENCE_RGB), static=True)
        self._log(NAV_ROUTE, rr.LineStrips3D([_xyz(nav_route, 2 * LINE_Z_M)], radii=ROUTE_RADIUS_M,
                                             colors=viz.NAV_RGB), static=True)
        if world is not None:
            self._log(MAP, ground(world), static=True)

    def _log(self, entity: str, value, *, static: bool = False) -> None:
        self.stream.log(_path(self.prefix, entity), value, static=static)

    def at(self, decision: int, time_s: float) -> None:
        """What is logged next belongs to ``decision``, ``time_s`` seconds into the episode."""
        self.stream.set_time(DECISION, sequence=int(decision))
        self.stream.set_time(TIME, duration=float(time_s))

    def decision(self, decision: int, time_s: float, *, images, pose, gnss_pose=None, predicted=None,
                 executed=None, pedestrians=None) -> None:
        """One decision: the frames (C, H, W, 3) uint8, the robot's pose (3,) and the GNSS pose
        (3,) or None (world x, y metres, yaw radians), the policy's and the executed (N, 3)
        egocentric trajectories or None, the pedestrians (P, 2) world metres or None."""
        self.at(decision, time_s)
        for name, image in zip(self.camera_names, np.asarray(images)):
            self._log(f"{CAMERAS}/{name}", rr.Image(np.ascontiguousarray(image)).compress(jpeg_quality=JPEG_QUALITY))
        self.pose(pose)
        if _finite(gnss_pose):
            self._log(GNSS, rr.Points3D(_xyz(gnss_pose[:2], 3 * LINE_Z_M), radii=POINT_RADIUS_M, colors=GNSS_RGB))
            waypoints = self.roadbook(gnss_pose)
            self._log(ROADBOOK, rr.Points3D(_xyz(geometry.ego_to_world_points(waypoints, pose), 3 * LINE_Z_M),
                                            radii=POINT_RADIUS_M, colors=ROADBOOK_RGB))
        else:
            self._log(GNSS, rr.Clear(recursive=False))
            self._log(ROADBOOK, rr.Clear(recursive=False))
        for entity, trajectory, colour in ((EXECUTED, executed, EXECUTED_RGB), (PREDICTED, predicted, PREDICTED_RGB)):
            if entity not in self.trajectories:
                continue
            if trajectory is None or not _finite(pose):
                self._log(entity, rr.Clear(recursive=False))
            else:
                points = np.concatenate([np.asarray(pose[None, :2], np.float64),
                                         geometry.ego_to_world_points(np.asarray(trajectory)[:, :2], pose)])
                self._log(entity, rr.LineStrips3D([_xyz(points, 4 * LINE_Z_M)], radii=PATH_RADIUS_M, colors=colour))
        if pedestrians is not None:
            self._log(PEDESTRIANS, rr.Points3D(_xyz(pedestrians, 0.85), radii=0.3, colors=viz.PEDESTRIAN_RGB))

    def roadbook(self, gnss_pose) -> np.ndarray:
        """(R, 2) egocentric metres: the roadbook's waypoints at ``gnss_pose`` (3,)."""
        return make_roadbook(self.nav_route, np.asarray(gnss_pose, np.float64), horizon_m=self.roadbook_m[0],
                             step_m=self.roadbook_m[1], turns=self.turns).waypoints

    def pose(self, pose) -> None:
        """The robot's footprint at ``pose`` (3,) world metres, radians, and the path driven up
        to it (at the time last set: ``at``)."""
        if not _finite(pose):
            self._log(ROBOT, rr.Clear(recursive=True))
            return
        pose = np.asarray(pose, np.float64)
        length, width = self.footprint_m
        self._log(ROBOT, rr.Boxes3D(centers=_xyz(pose[:2], ROBOT_HEIGHT_M / 2),
                                    half_sizes=[[length / 2, width / 2, ROBOT_HEIGHT_M / 2]],
                                    rotation_axis_angles=[rr.RotationAxisAngle(axis=[0.0, 0.0, 1.0],
                                                                               radians=float(pose[2]))],
                                    colors=viz.AGENT_RGB, fill_mode="solid"))
        self._log(HEADING, rr.Arrows3D(origins=_xyz(pose[:2], ROBOT_HEIGHT_M + 0.05),
                                       vectors=[[math.cos(pose[2]), math.sin(pose[2]), 0.0]], colors=(255, 255, 255)))
        self.driven.append(pose[:2])
        if len(self.driven) > 1:
            self._log(DRIVEN_PATH, rr.LineStrips3D([_xyz(np.stack(self.driven))], radii=PATH_RADIUS_M,
                                                   colors=viz.DRIVEN_RGB))

    def event(self, entity: str, text: str, level: str = "WARN") -> None:
        """A text event (``events/...``) at the time last set (``at``)."""
        self._log(entity, rr.TextLog(text, level=level))


def ground(world: World) -> rr.Mesh3D:
    """The city's bird's-eye map (``viz.birdseye``) as a textured rectangle over the world's raster."""
    image = viz.birdseye(world, size_px=MAP_PX)
    rows, cols = np.asarray(world.semantic).shape
    (x0, y0), res = np.asarray(world.origin, np.float64), float(world.resolution)
    x1, y1 = x0 + cols * res, y0 + rows * res
    corners = np.array([[x0, y1, 0.0], [x1, y1, 0.0], [x1, y0, 0.0], [x0, y0, 0.0]], np.float32)
    return rr.Mesh3D(vertex_positions=corners, triangle_indices=[[0, 2, 1], [0, 3, 2]],
                     vertex_texcoords=[[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]], albedo_texture=image)


# ----------------------------------------------------------------------------- a recorded drive

def late_text(extra: dict) -> str:
    """The ``events/late`` text of a decision's recorded extras."""
    rtt = extra.get("round_trip_ms")
    return "reply after its decision, discarded" + (f" ({rtt:.0f} ms round trip)" if rtt is not None else "")


def write_drive(path: str, name: str, steps, *, reference_route, nav_route, extras: Sequence[dict],
                executed: Sequence[np.ndarray | None], predicted: Sequence[np.ndarray | None] | None = None,
                turn_rows=None, end: str | None = None, camera_names: Sequence[str],
                roadbook_m=(ROADBOOK_HORIZON_M, ROADBOOK_STEP_M)) -> str:
    """Writes a recorded episode (``data.episodes.StepRecord`` steps, one per decision, at their
    ``time_s``) to ``path``; returns it.

    extras: each step's recorded extras (``serving.recording.Decision.extras``; {} where there is
    none): its stop, lateness and takeover become events; a step's ``reward_terms.collision`` a
    contact. executed / predicted: per step the (N, 3) executed and the policy's trajectory, or
    None. turn_rows: the nav app's turns as (K, 3) rows (``policy.transforms.turn_rows``), or None;
    end: how the episode ended (an event at its last decision).
    """
    turns = None if turn_rows is None else app_turns(np.asarray(turn_rows, np.float64))
    stream = open_recording(path, name, drive_view("", camera_names))
    try:
        drive = DriveLog(stream, reference_route=reference_route, nav_route=nav_route, camera_names=camera_names,
                         turns=turns, roadbook_m=roadbook_m,
                         trajectories=(EXECUTED,) if predicted is None else (EXECUTED, PREDICTED))
        for t, step in enumerate(steps):
            extra = extras[t] if t < len(extras) else {}
            drive.decision(t, step.time_s, images=step.images, pose=np.asarray(step.pose, np.float64),
                           gnss_pose=None if step.gnss_pose is None else np.asarray(step.gnss_pose, np.float64),
                           predicted=None if predicted is None else predicted[t], executed=executed[t])
            if extra.get("stop"):
                drive.event(STOP, str(extra["stop"]))
            if extra.get("late"):
                drive.event(LATE, late_text(extra))
            if extra.get("takeover"):
                drive.event(TAKEOVER, "the operator had taken over", level="INFO")
            if step.reward_terms.collision:
                drive.event(CONTACT, "contact", level="ERROR")
        if end is not None and steps:
            drive.event(END, end, level="INFO")
    finally:
        stream.disconnect()
    return path


# ----------------------------------------------------------------------------- a simulated episode

def contact_text(contacts) -> str | None:
    """The ``events/contact`` text of one decision's contacts (4,) bool (``env.CONTACT_KINDS``),
    None without any."""
    kinds = [kind for kind, touched in zip(env_lib.CONTACT_KINDS, np.asarray(contacts, bool)) if touched]
    return ", ".join(kinds) if kinds else None


def end_text(outcome: dict) -> str:
    """The ``events/end`` text of an episode's outcome (``sim.rollout.Rollout.outcome``)."""
    why = ("reached the goal" if outcome["reached_goal"] else
           "left the route corridor" if outcome["out_of_corridor"] else "time limit")
    return f"{why}: {outcome['route_completion']:.0%} of the route in {outcome['steps']} decisions"


class EvaluationLog:
    """The episodes of an evaluation, each under ``episode_prefix(seed)``, in the recording
    ``path``: ``on_decision`` is a ``sim.rollout.run`` hook (its running episodes' observations,
    the policy's trajectories, contacts, invalid trajectories and ends). The file is complete
    once ``close`` returns.

    seeds: every episode to come (the viewer shows one tab each); roadbook_m: (horizon, step)
    metres of the roadbook the policy reads.
    """

    def __init__(self, path: str, config: env_lib.EnvConfig, seeds: Sequence[int], *,
                 roadbook_m=(ROADBOOK_HORIZON_M, ROADBOOK_STEP_M)):
        self.path, self.config, self.roadbook_m = path, config, roadbook_m
        names = config.camera.names
        tabs = rrb.Tabs(*[drive_view(episode_prefix(s), names, name=episode_prefix(s)) for s in seeds])
        self.stream = open_recording(path, f"evaluation {config.task}/{config.split}", tabs)
        self._drives: dict[int, DriveLog] = {}

    def _drive(self, run: rollout_lib.Rollout, b: int) -> DriveLog:
        seed = run.seeds[b]
        if seed not in self._drives:
            params = jax.tree.map(lambda a: np.asarray(a[b]), run.params)
            self._drives[seed] = DriveLog(
                self.stream, prefix=episode_prefix(seed), reference_route=params.reference_route,
                nav_route=params.nav_route[: int(params.nav_route_len)], camera_names=self.config.camera.names,
                footprint_m=self.config.footprint_m, roadbook_m=self.roadbook_m, world=params.world)
        return self._drives[seed]

    def on_decision(self, run: rollout_lib.Rollout, decision: rollout_lib.Decision) -> None:
        """Logs the decision of every episode that was running at it and, for one it ended, its
        last pose and how it ended (a decision later)."""
        obs = jax.tree.map(np.asarray, decision.observation)
        after = np.asarray(run.obs.pose)
        dt = 1.0 / self.config.decision_hz
        socialnav = self.config.task == "socialnav"
        for b in np.flatnonzero(decision.running):
            drive = self._drive(run, b)
            trajectory = decision.action[b]
            invalid = bool(decision.info["invalid_action"][b])
            drive.decision(decision.t, decision.t * dt, images=obs.images[b], pose=obs.pose[b],
                           gnss_pose=obs.gnss_pose[b], predicted=trajectory, executed=None if invalid else trajectory,
                           pedestrians=obs.privileged.ped_xy[b][obs.privileged.ped_valid[b]] if socialnav else None)
            if invalid:
                drive.event(STOP, "invalid trajectory: the robot stood still")
            touched = contact_text(decision.info["contacts"][b])
            if touched is not None:
                drive.event(CONTACT, touched, level="ERROR")
            if decision.done[b]:
                drive.at(decision.t + 1, (decision.t + 1) * dt)
                drive.pose(after[b])
                drive.event(END, end_text(run.outcome(b)), level="INFO")

    def close(self) -> None:
        """Completes the file."""
        self.stream.disconnect()


# ----------------------------------------------------------------------------- a scene

def write_scene(path: str, name: str, *, world: World, start_pose, reference_route, nav_route, images,
                camera_names: Sequence[str], footprint_m=(viz.AGENT_LENGTH_M, viz.AGENT_WIDTH_M)) -> str:
    """Writes a task start to ``path`` as decision 0: the city, the routes (M, 2) world metres,
    the robot at ``start_pose`` (3,) with its roadbook (the GNSS pose exact) and the cameras'
    frames (C, H, W, 3) uint8; returns ``path``."""
    stream = open_recording(path, name, drive_view("", camera_names))
    try:
        drive = DriveLog(stream, reference_route=reference_route, nav_route=nav_route, camera_names=camera_names,
                         footprint_m=footprint_m, world=world, trajectories=())
        pose = np.asarray(start_pose, np.float64)
        drive.decision(0, 0.0, images=images, pose=pose, gnss_pose=pose)
    finally:
        stream.disconnect()
    return path
