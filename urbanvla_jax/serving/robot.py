"""``python -m urbanvla_jax.deploy``: the robot's side of remote driving, one decision every 0.5 s.

    python -m urbanvla_jax.deploy --server ws://GPU_HOST:8000 [--token T] \\
        --robot sim [--task pointnav] [--split test] [--route-noise app] [--seed 10000] [--episodes 1]
    python -m urbanvla_jax.deploy --server ws://GPU_HOST:8000 --robot cameras \\
        --cameras 0,1,2,3 --gnss /dev/ttyUSB0 --route route.gpx [--origin LAT,LON[,ALT]]
    common: [--gnss NMEA_LOG] [--route route.gpx|route.geojson] [--dry-run] [--record DIR]
            [--rate-hz 2] [--max-step-m 1.5] [--max-decisions K] [--json OUT]

Each decision: read the cameras (front, left, right, rear: OpenCV device indices, video files
or RTSP URLs; or the simulator's renders with ``--robot sim``) and the GNSS pose (NMEA from a
serial device or a log, WGS-84 -> the route's ENU frame, heading from the course over ground),
send them with the route (a GPX or GeoJSON export of a map app; its turn instructions, when
present, give the next-turn cue instead of corner detection) to the server, and hand the
trajectory to the actuator. Safety first:

* a camera frame or GNSS fix older than one decision, no GNSS fix, or no server reply within one
  decision -> a stop command (and the robot goes on trying; a server that comes back resumes it);
* every trajectory is clipped to ``max_step_m`` (1.5 m, the step the policy was trained with);
* ``--dry-run`` prints the commands and executes none.

Actuators are pluggable (``Actuator``: ``command(trajectory)`` / ``stop(reason)``): a logging one and
the simulator are built in. With ``--record DIR`` every decision (images, poses, route, trajectory,
timings) is written in the episode format (``data.episodes``, source ``teleop``) with reward terms
from the recorded route; ``SIGUSR1`` marks a contact at the current decision (the operator's flag).
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import cv2
import jax
import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.data import episodes as E
from urbanvla_jax.route import geo
from urbanvla_jax.serving.client import PolicyClient, ServerError
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import rollout as rollout_lib

CAMERA_NAMES = ("front", "left", "right", "rear")


def clip_trajectory(trajectory: np.ndarray, max_step_m: float) -> np.ndarray:
    """(N, 3) egocentric trajectory whose path (origin -> waypoints) is cut at ``max_step_m``
    metres: the first waypoint beyond moves back along its segment to that length, later ones
    onto it; yaws are kept."""
    trajectory = np.asarray(trajectory, np.float64)
    points = np.concatenate([np.zeros((1, 2)), trajectory[:, :2]])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0), axis=1))])
    if arc[-1] <= max_step_m:
        return trajectory.astype(np.float32)
    out = trajectory.copy()
    k = int(np.searchsorted(arc, max_step_m, side="right"))       # waypoint k-1 is the first beyond
    fraction = (max_step_m - arc[k - 1]) / max(arc[k] - arc[k - 1], 1e-12)
    cut = points[k - 1] + fraction * (points[k] - points[k - 1])
    out[k - 1:, :2] = cut
    out[k:, 2] = out[k - 1, 2]
    return out.astype(np.float32)


@dataclasses.dataclass
class Reading:
    """What the robot's sensors give for one decision (world frame: ENU metres, yaw radians)."""
    images: np.ndarray | None          # (C, H, W, 3) uint8, or None when a camera gave nothing
    image_stamps: np.ndarray           # (C,) seconds on the loop's clock
    gnss_pose: np.ndarray | None       # (3,), or None without a fix
    gnss_stamp: float
    route: np.ndarray                  # (M, 2)
    turns: list | None = None          # the app's turns (roadbook.Turn), or None


class Actuator(Protocol):
    def command(self, trajectory: np.ndarray) -> None:
        """Execute (N, 3) egocentric waypoints (x, y metres, yaw radians), already clipped."""

    def stop(self, reason: str) -> None:
        """Stand still (brakes on) for this decision."""


class LoggingActuator:
    """Prints one JSON line per command (the ``--dry-run`` actuator)."""

    def __init__(self, stream=None):
        self.stream = stream

    def command(self, trajectory: np.ndarray) -> None:
        print(json.dumps({"command": np.round(trajectory, 3).tolist()}), file=self.stream or sys.stdout, flush=True)

    def stop(self, reason: str) -> None:
        print(json.dumps({"stop": reason}), file=self.stream or sys.stdout, flush=True)


class SimRobot:
    """One simulator episode (a ``sim.rollout.Rollout`` of one) as a robot: its renders and GNSS
    pose as sensors, ``command`` / ``stop`` (zero motion) step it, with the loop's clock advancing
    one decision per step."""

    def __init__(self, config: env_lib.EnvConfig, seed: int, num_waypoints: int = 8):
        self.config, self.seed, self.num_waypoints = config, int(seed), num_waypoints
        self.rollout = rollout_lib.Rollout(config, [seed])
        self.done = False

    @property
    def obs(self) -> env_lib.Observation:
        """The current observation batch (of one)."""
        return self.rollout.obs

    def read(self, now: float) -> Reading:
        o = jax.tree.map(lambda x: np.asarray(x[0]), self.rollout.obs)
        n = int(o.nav_route_len)
        return Reading(images=o.images, image_stamps=np.full(len(o.images), now),
                       gnss_pose=o.gnss_pose.astype(np.float64), gnss_stamp=now,
                       route=o.nav_route[:n].astype(np.float64))

    def command(self, trajectory: np.ndarray) -> None:
        self.done = bool(self.rollout.step(np.asarray(trajectory)[None]).done[0])

    def stop(self, reason: str) -> None:
        del reason
        self.command(np.zeros((self.num_waypoints, 3), np.float32))      # a path under 5 cm: stand still

    def record(self) -> dict:
        """The episode's outcome (``Rollout.outcome``), as ``evaluate.rollout`` gives it."""
        return self.rollout.outcome(0)


class OpenCVCamera:
    """One camera: an OpenCV device index, a video file or a stream URL, read in its own thread
    (the newest frame and the loop-clock time it arrived). A video file plays at its frame rate,
    as a camera would deliver it; at its end the frames age and the loop stops the robot."""

    def __init__(self, source: str, clock):
        self.source = source
        self.capture = cv2.VideoCapture(int(source) if source.isdigit() else source)
        if not self.capture.isOpened():
            raise ValueError(f"cameras: cannot open {source!r}")
        fps = self.capture.get(cv2.CAP_PROP_FPS) if Path(source).is_file() else 0.0
        self.frame_period_s = 1.0 / fps if fps > 0 else 0.0
        self.clock, self.frame, self.stamp = clock, None, -math.inf
        self._lock, self._closed = threading.Lock(), threading.Event()
        self._thread = threading.Thread(target=self._grab, daemon=True, name=f"camera-{source}")
        self._thread.start()

    def _grab(self) -> None:
        while not self._closed.is_set():
            ok, bgr = self.capture.read()
            if not ok:
                break
            with self._lock:
                self.frame, self.stamp = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), self.clock()
            self._closed.wait(self.frame_period_s)
        self.capture.release()

    def close(self) -> None:
        """Stops reading and releases the device or file."""
        self._closed.set()
        self._thread.join(5.0)

    def latest(self) -> tuple[np.ndarray | None, float]:
        with self._lock:
            return self.frame, self.stamp


class NmeaGnss:
    """GNSS poses from NMEA sentences: a log file (replayed on the loop's clock from its first fix's
    UTC time) or a serial device (read in a thread, stamped on arrival). Heading: the course over
    ground of the latest RMC fix moving faster than ``min_speed_mps`` (else the previous one)."""

    def __init__(self, path: str, origin: geo.Origin, clock, *, replay: bool, min_speed_mps: float = 0.3):
        self.origin, self.clock, self.min_speed_mps = origin, clock, min_speed_mps
        self.fixes: list[tuple[float, geo.Fix]] = []
        self._lock = threading.Lock()
        if replay:
            fixes = [f for f in (geo.parse_fix(line) for line in Path(path).read_text(errors="replace").splitlines())
                     if f]
            if not fixes:
                raise ValueError(f"gnss: no valid GGA / RMC fix in {path}")
            start, t0 = clock(), fixes[0].time_s
            self.fixes = [(start + (f.time_s - t0), f) for f in fixes]
        else:
            threading.Thread(target=self._read, args=(path,), daemon=True, name="gnss").start()

    def _read(self, path: str) -> None:
        with open(path, errors="replace") as stream:
            for line in stream:
                fix = geo.parse_fix(line)
                if fix is not None:
                    with self._lock:
                        self.fixes.append((self.clock(), fix))

    def latest(self, now: float) -> tuple[np.ndarray | None, float]:
        """(pose (3,) ENU, its stamp) of the newest fix at ``now``; (None, -inf) before any."""
        with self._lock:
            seen = [(t, f) for t, f in self.fixes if t <= now + 1e-9]
        if not seen:
            return None, -math.inf
        stamp, fix = seen[-1]
        yaw = 0.0
        for _, f in reversed(seen):
            if f.course_deg is not None and (f.speed_mps or 0.0) >= self.min_speed_mps:
                yaw = geo.course_to_yaw(f.course_deg)
                break
        xy = geo.to_enu(fix.lat_deg, fix.lon_deg, fix.alt_m, self.origin)
        return np.array([xy[0], xy[1], yaw]), stamp


@dataclasses.dataclass
class Decision:
    """One tick of the loop: the command sent (or the stop and its reason) and its timings."""
    index: int
    time_s: float
    trajectory: np.ndarray | None
    stop: str | None
    round_trip_ms: float | None
    server_timings_ms: dict | None


class Driver:
    """The robot loop of one drive: sensors -> safety checks -> server -> clipping -> actuator."""

    def __init__(self, client: PolicyClient, actuator: Actuator, *, period_s: float = 0.5, max_step_m: float = 1.5,
                 num_waypoints: int = 8, dry_run: bool = False, log: Actuator | None = None):
        self.client, self.actuator, self.period_s, self.max_step_m = client, actuator, period_s, max_step_m
        self.num_waypoints, self.dry_run = num_waypoints, dry_run
        self.log = log or (LoggingActuator() if dry_run else None)
        self.decisions: list[Decision] = []
        self.contact_marks: set[int] = set()

    def mark_contact(self) -> None:
        """The operator's flag: a contact at the current decision (recorded as a collision)."""
        self.contact_marks.add(len(self.decisions))

    def _halt(self, index, now, reason) -> Decision:
        for target in (self.log,) if self.dry_run else (self.actuator, self.log):
            if target is not None:
                target.stop(reason)
        return Decision(index, now, None, reason, None, None)

    def step(self, reading: Reading, now: float) -> Decision:
        index = len(self.decisions)
        decision = self._decide(index, reading, now)
        self.decisions.append(decision)
        return decision

    def _decide(self, index: int, reading: Reading, now: float) -> Decision:
        if reading.images is None:
            return self._halt(index, now, "camera: no frame")
        ages = now - np.asarray(reading.image_stamps, np.float64)
        if np.any(ages > self.period_s):
            worst = int(np.argmax(ages))
            return self._halt(index, now,
                              f"camera {CAMERA_NAMES[worst] if worst < 4 else worst}: frame {ages[worst]:.2f} s old")
        if reading.gnss_pose is None:
            return self._halt(index, now, "gnss: no fix")
        if now - reading.gnss_stamp > self.period_s:
            return self._halt(index, now, f"gnss: fix {now - reading.gnss_stamp:.2f} s old")
        observation = {"images": reading.images, "gnss_pose": reading.gnss_pose, "nav_route": reading.route,
                       "nav_route_len": np.int32(len(reading.route))}
        if reading.turns:
            observation["turns"] = np.array([[*t.position_xy, 1.0 if t.direction == "left" else -1.0]
                                             for t in reading.turns], np.float64)
        start = time.perf_counter()
        try:
            trajectory = self.client.infer(observation)
        except (ConnectionError, TimeoutError, ServerError) as e:
            return self._halt(index, now, f"server: {e}")
        round_trip = 1e3 * (time.perf_counter() - start)
        trajectory = clip_trajectory(trajectory, self.max_step_m)
        if self.log is not None:
            self.log.command(trajectory)
        if not self.dry_run:
            self.actuator.command(trajectory)
        return Decision(index, now, trajectory, None, round_trip, self.client.last_timings)


class Recorder:
    """A drive as one episode of a ``teleop`` dataset (``data.episodes``): images, GNSS poses, the
    route, the executed trajectory (zeros on a stop) as action and target, and reward terms from
    the route: completion = progress along it / its length, deviation = beyond ``corridor_m`` of
    it, collision = the operator's contact marks."""

    def __init__(self, root: str, *, azimuths: Sequence[float], image_size: tuple[int, int], period_s: float,
                 num_waypoints: int, corridor_m: float = 5.0):
        cameras = tuple(E.CameraInfo(CAMERA_NAMES[i] if i < 4 else f"camera{i}", float(a), image_size[0],
                                     image_size[1], 90.0) for i, a in enumerate(azimuths))
        self.info = E.DatasetInfo(source="teleop", split="train", task="", cameras=cameras, decision_dt_s=period_s,
                                  num_waypoints=num_waypoints, image_codec="png")
        self.writer = E.DatasetWriter(root, self.info)
        self.corridor_m, self.readings = corridor_m, []

    def add(self, reading: Reading, decision: Decision, true_pose: np.ndarray | None = None) -> None:
        self.readings.append((reading, decision, true_pose))

    def finish(self, episode: int, contact_marks: set[int], meta: dict) -> None:
        if not self.readings:
            return
        route = geometry.check_polyline(self.readings[0][0].route, "route")
        arc = geometry.arc_length(route)
        progress = []
        for reading, _, pose in self.readings:
            where = pose if pose is not None else reading.gnss_pose
            progress.append(geometry.project(route, where[:2], arc) if where is not None else None)
        steps, best = [], 0.0
        n = self.info.num_waypoints
        ref, nav = E.route_id(episode, "reference"), E.route_id(episode, "nav")
        for t, (reading, decision, pose) in enumerate(self.readings):
            here = progress[t]
            after = progress[t + 1] if t + 1 < len(progress) else here
            gain = 0.0 if after is None else max(float(after.arc_m) - best, 0.0)
            best += gain
            executed = decision.trajectory if decision.trajectory is not None else np.zeros((n, 3), np.float32)
            gnss = reading.gnss_pose if reading.gnss_pose is not None else np.full(3, np.nan)
            steps.append(E.StepRecord(
                images=reading.images, pose=(pose if pose is not None else np.nan_to_num(gnss)).astype(np.float32),
                gnss_pose=np.nan_to_num(gnss).astype(np.float32), reference_route_id=ref, nav_route_id=nav,
                action=executed, expert_trajectory=executed,
                reward_terms=E.RewardTerms(gain / max(float(arc[-1]), 1e-6), t in contact_marks,
                                           bool(here is not None and abs(float(here.lateral_m)) > self.corridor_m)),
                done=t == len(self.readings) - 1, time_s=decision.time_s - self.readings[0][1].time_s))
        self.writer.write_episode(episode, steps, {ref: route, nav: route}, meta)
        self.readings = []

    def close(self) -> dict:
        return self.writer.finalize()


# ----------------------------------------------------------------------------- command line

def _connect(args, timeout_s: float) -> PolicyClient:
    return PolicyClient(args.server, token=args.token, timeout_s=timeout_s)


def drive_sim(args, client: PolicyClient) -> list[dict]:
    """``--robot sim``: ``--episodes`` episodes from ``--seed``, each one robot; raw records."""
    camera = render_lib.CameraConfig(height=args.image_size, width=args.image_size)
    config = env_lib.EnvConfig(task=args.task, split=args.split, route_noise=args.route_noise, camera=camera)
    period = 1.0 / args.rate_hz
    gnss = route = None
    if args.route:
        geo_route = geo.load_route(args.route)
        origin = _origin(args, geo_route)
        route = geo_route.enu(origin)
        if args.gnss:
            gnss = NmeaGnss(args.gnss, origin, lambda: 0.0, replay=True)
    records = []
    recorder = _recorder(args, client, period)
    for episode, seed in enumerate(range(args.seed, args.seed + args.episodes)):
        robot = SimRobot(config, seed, num_waypoints=client.metadata["num_waypoints"] if client.metadata else 8)
        driver = Driver(client, robot, period_s=period, max_step_m=args.max_step_m, dry_run=args.dry_run)
        _reset(client)
        for tick in range(args.max_decisions or 10**9):
            if robot.done:
                break
            now = tick * period
            reading = robot.read(now)
            if route is not None:
                reading.route, reading.turns = route
            if gnss is not None:
                reading.gnss_pose, reading.gnss_stamp = gnss.latest(now)
            decision = driver.step(reading, now)
            if recorder is not None:
                recorder.add(reading, decision, np.asarray(robot.obs.pose[0], np.float64))
        records.append({**robot.record(), "stops": sum(d.stop is not None for d in driver.decisions),
                        "decisions": len(driver.decisions)})
        if recorder is not None:
            recorder.finish(episode, driver.contact_marks, {"seed": seed, "stops": records[-1]["stops"]})
    if recorder is not None:
        recorder.close()
    return records


def drive_cameras(args, client: PolicyClient) -> list[dict]:
    """``--robot cameras``: real sensors at ``--rate-hz`` on the wall clock, the logging actuator."""
    if not (args.cameras and args.gnss and args.route):
        raise SystemExit("--robot cameras needs --cameras, --gnss and --route")
    period, clock = 1.0 / args.rate_hz, time.monotonic
    geo_route = geo.load_route(args.route)
    origin = _origin(args, geo_route)
    route, turns = geo_route.enu(origin)
    _reset(client)                                    # connect: the metadata gives the image size
    cameras = [OpenCVCamera(s, clock) for s in args.cameras.split(",")]
    gnss = NmeaGnss(args.gnss, origin, clock, replay=Path(args.gnss).is_file() and not args.gnss.startswith("/dev/"))
    try:
        return _camera_loop(args, client, cameras, gnss, route, turns, period, clock)
    finally:
        for camera in cameras:
            camera.close()


def _camera_loop(args, client, cameras, gnss, route, turns, period, clock) -> list[dict]:
    driver = Driver(client, LoggingActuator(), period_s=period, max_step_m=args.max_step_m, dry_run=args.dry_run)
    recorder = _recorder(args, client, period)
    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGUSR1, lambda *_: driver.mark_contact())
    size = tuple(client.metadata["image_size"]) if client.metadata else None
    next_tick = clock()
    for _ in range(args.max_decisions or 10**9):
        now = clock()
        frames = [c.latest() for c in cameras]
        images = None
        if all(f is not None for f, _ in frames):
            images = np.stack([cv2.resize(f, (size[1], size[0]), interpolation=cv2.INTER_AREA) if size else f
                               for f, _ in frames])
        pose, stamp = gnss.latest(now)
        reading = Reading(images, np.array([s for _, s in frames]), pose, stamp, route, turns)
        decision = driver.step(reading, now)
        if recorder is not None and images is not None:
            recorder.add(reading, decision)
        next_tick += period
        time.sleep(max(next_tick - clock(), 0.0))
    if recorder is not None:
        recorder.finish(0, driver.contact_marks, {"route": str(args.route)})
        recorder.close()
    return [{"decisions": len(driver.decisions), "stops": sum(d.stop is not None for d in driver.decisions)}]


def _origin(args, route: geo.GeoRoute) -> geo.Origin:
    if not args.origin:
        return route.origin()
    parts = [float(v) for v in args.origin.split(",")]
    if len(parts) not in (2, 3):
        raise SystemExit(f"--origin: expected LAT,LON[,ALT], got {args.origin!r}")
    return geo.Origin(*parts)


def _reset(client: PolicyClient) -> None:
    try:
        client.reset()
    except (ConnectionError, TimeoutError, ServerError):
        pass                                 # the first decision reports it and stops the robot


def _recorder(args, client: PolicyClient, period: float) -> Recorder | None:
    if not args.record:
        return None
    if client.metadata is None:
        _reset(client)
    meta = client.metadata
    if meta is None:
        raise SystemExit(f"--record: the server at {args.server} is not reachable to read the policy's cameras")
    return Recorder(args.record, azimuths=meta["azimuths"], image_size=tuple(meta["image_size"]), period_s=period,
                    num_waypoints=meta["num_waypoints"])


def main(argv: Sequence[str] | None = None) -> list[dict]:
    parser = argparse.ArgumentParser(prog="python -m urbanvla_jax.deploy", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--server", required=True, help="ws://HOST:PORT of `python -m urbanvla_jax.serve`")
    parser.add_argument("--token", default=None)
    parser.add_argument("--robot", default="sim", choices=("sim", "cameras"))
    parser.add_argument("--cameras", default="", help="front,left,right,rear: device index, video file or URL each")
    parser.add_argument("--gnss", default="", help="NMEA serial device or log file")
    parser.add_argument("--route", default="", help="GPX or GeoJSON route (WGS-84)")
    parser.add_argument("--origin", default="", help="LAT,LON[,ALT] of the ENU frame (default: the route's start)")
    parser.add_argument("--rate-hz", type=float, default=2.0)
    parser.add_argument("--max-step-m", type=float, default=env_lib.EnvConfig().max_step_m,
                        help="trajectories are cut to this path length, metres")
    parser.add_argument("--max-decisions", type=int, default=0, help="stop after this many decisions (0: none)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, execute none")
    parser.add_argument("--record", default="", help="write the drive as a teleop episode dataset here")
    parser.add_argument("--json", default="", help="write the per-episode results here")
    parser.add_argument("--task", default="pointnav", choices=env_lib.TASKS)
    parser.add_argument("--split", default="test", choices=env_lib.SPLITS)
    parser.add_argument("--route-noise", default="app", choices=env_lib.ROUTE_NOISES)
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--episodes", type=int, default=1)
    parser.add_argument("--image-size", type=int, default=64)
    args = parser.parse_args(argv)
    if args.rate_hz <= 0 or args.episodes < 1 or args.max_step_m <= 0:
        parser.error("--rate-hz, --max-step-m: expected > 0; --episodes: expected >= 1")
    if args.dry_run and not args.max_decisions:
        parser.error("--dry-run: needs --max-decisions (nothing moves, so no episode ends by itself)")
    client = _connect(args, timeout_s=1.0 / args.rate_hz)
    try:
        records = drive_sim(args, client) if args.robot == "sim" else drive_cameras(args, client)
    finally:
        client.close()
    summary = [{k: v for k, v in r.items() if not isinstance(v, np.ndarray)} for r in records]
    print(json.dumps(summary))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
    return records


if __name__ == "__main__":
    main()
