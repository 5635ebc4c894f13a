"""``python -m urbanvla_jax.deploy``: the robot's side of remote driving, one decision every 0.5 s.

    python -m urbanvla_jax.deploy --server ws://GPU_HOST:8000 [--token-file F | env URBANVLA_SERVE_TOKEN] \\
        --robot sim [--task pointnav] [--split test] [--route-noise app] [--seed 10000] [--episodes 1]
    python -m urbanvla_jax.deploy --server ws://GPU_HOST:8000 --robot cameras \\
        --cameras 0,1,2,3 --gnss /dev/ttyUSB0 --route route.gpx [--origin LAT,LON[,ALT]] \\
        [--actuator NAME [--actuator-option KEY=VALUE ...]] [--camera-fov 90] [--heading DEG]
    common: [--gnss NMEA_LOG] [--route route.gpx|route.geojson] [--dry-run] [--record DIR]
            [--rate-hz 2] [--max-step-m 1.5] [--max-reverse-m 1] [--max-heading-age-s S] [--max-decisions K]
            [--json OUT]

Each decision: read the cameras (front, left, right, rear: OpenCV device indices, video files
or RTSP URLs; or the simulator's renders with ``--robot sim``) and the GNSS pose (NMEA from a
serial device or a log, WGS-84 -> the route's ENU frame), send them with the route (a GPX or
GeoJSON export of a map app; its turn instructions, when present, give the next-turn cue) and
the frames' capture time to the server, and hand the checked, clipped trajectory to the actuator
with an expiry of one decision plus ``--command-margin-s``.

The robot stands still (a stop command, with its reason recorded) when:

* a camera frame or the GNSS fix is older than one decision, missing, or of unknown age;
* the heading is unknown (no motion yet, no HDT compass sentence, no ``--heading``) or older than
  ``--max-heading-age-s`` (one decision);
* the server cannot be reached, answers an error, replies later than one decision after the
  frames were captured (the reply is discarded and counted), or takes no request by then;
* the server serves another model than the drive's (``model_identity``: the params' content
  digest and the input spec), checked on every connection;
* the trajectory is not (N, 3) finite numbers within ``safety.TrajectoryLimits``, or would back
  the robot up past the drive's ``--max-reverse-m``;
* the operator took over (``SIGUSR2`` toggles it; ``SIGUSR1`` marks a contact);
* the loop ends for any reason: the drive's end, an error, Ctrl-C or SIGTERM (exit 130 / 143).

Without new commands an actuator stops by itself when the last one expires (``serving.actuators``).
After a stall the loop skips the ticks it missed. ``--dry-run`` prints the commands and executes
none. ``--record DIR`` writes each decision as it happens (``serving.recording``).
"""
from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import jax
import numpy as np

from urbanvla_jax import cli
from urbanvla_jax.data import episodes as E
from urbanvla_jax.policy.transforms import resize_images, turn_rows
from urbanvla_jax.route import geo
from urbanvla_jax.serving import actuators as actuators_lib
from urbanvla_jax.serving import recording, safety
from urbanvla_jax.serving.client import PolicyClient, RefusedError, ServerError, read_token, robot_observation
from urbanvla_jax.serving.recording import Decision, Recorder
from urbanvla_jax.serving.sensors import NmeaGnss, OpenCVCamera, Reading, stack_frames
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import rollout as rollout_lib

SIGNAL_EXIT = {signal.SIGINT: 130, signal.SIGTERM: 143, signal.SIGHUP: 129}


class Interrupted(BaseException):
    """SIGINT or SIGTERM arrived: the loop stops the robot, commits the recording and exits."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


class SimRobot:
    """One simulator episode (a ``sim.rollout.Rollout`` of one) as a robot: its renders and GNSS
    pose as sensors and an actuator that holds the latest command (``stop``: stand still);
    ``advance`` lets one decision pass, executing what it holds. ``events`` lists every command
    and stop the loop gave it (tick, "command" / "stop", reason)."""

    def __init__(self, config: env_lib.EnvConfig, seed: int, num_waypoints: int = 8):
        self.config, self.seed, self.num_waypoints = config, int(seed), num_waypoints
        self.rollout = rollout_lib.Rollout(config, [seed])
        self.done = False
        self.held = np.zeros((num_waypoints, 3), np.float32)
        self.last: rollout_lib.Decision | None = None
        self.events: list[tuple[int, str, str]] = []

    @property
    def obs(self) -> env_lib.Observation:
        """The current observation batch (of one)."""
        return self.rollout.obs

    @property
    def true_pose(self) -> np.ndarray:
        """(3,) the robot's true world pose (x, y metres, yaw radians)."""
        return np.asarray(self.rollout.obs.pose[0], np.float64)

    def read(self, now: float) -> Reading:
        """The sensors at loop time ``now``: the renders (stamped ``now``), the GNSS pose, the
        nav-app route, and the simulated time as the frames' capture time."""
        o = jax.tree.map(lambda x: np.asarray(x[0]), self.rollout.obs)
        n = int(o.nav_route_len)
        return Reading(images=o.images, image_stamps=np.full(len(o.images), now),
                       gnss_pose=o.gnss_pose.astype(np.float64), gnss_stamp=now,
                       route=o.nav_route[:n].astype(np.float64), image_time=self.rollout.t / self.config.decision_hz)

    def command(self, trajectory: np.ndarray, valid_for_s: float) -> None:
        """Holds (N, 3) egocentric waypoints for the next ``advance``."""
        del valid_for_s                       # the simulator advances one decision per command
        self.held = np.asarray(trajectory, np.float32)
        self.events.append((self.rollout.t, "command", ""))

    def stop(self, reason: str) -> None:
        """Holds standing still."""
        self.held = np.zeros((self.num_waypoints, 3), np.float32)     # a path under 5 cm: stand still
        self.events.append((self.rollout.t, "stop", reason))

    def advance(self) -> None:
        """One decision passes: the simulator executes the held command."""
        self.last = self.rollout.step(self.held[None])
        self.done = bool(self.last.done[0])

    def reward_terms(self) -> E.RewardTerms:
        """The simulator's reward terms of the last decision (collisions from its contacts)."""
        r = self.last.rewards
        return E.RewardTerms(float(r["completion"][0]), bool(r["collision"][0] > 0), bool(r["deviation"][0] > 0))

    def record(self) -> dict:
        """The episode's outcome (``Rollout.outcome``), as ``evaluate.rollout`` gives it."""
        return self.rollout.outcome(0)


class Operator:
    """The operator's signals over a whole ``deploy``: a takeover (``SIGUSR2`` toggles it) lasts,
    across episodes too, until handed back; a contact mark (``SIGUSR1``) goes to the decision of
    the drive under way (``driver``), and outside a drive it is reported and ignored."""

    def __init__(self):
        self.takeover = False
        self.driver: Driver | None = None

    def toggle_takeover(self) -> None:
        """The operator takes over (the robot is stopped at once and the loop commands nothing
        until handed back) or hands back."""
        self.takeover = not self.takeover
        if self.takeover and self.driver is not None:
            self.driver.halt("operator: took over")

    def mark_contact(self) -> None:
        """The operator's flag: a contact at the current decision (recorded as a collision)."""
        if self.driver is not None:
            self.driver.contact_marks.add(len(self.driver.decisions))
        else:
            with contextlib.suppress(OSError, RuntimeError, ValueError):     # a signal may interrupt a write
                print("deploy: SIGUSR1 (a contact) came outside a drive: nothing to mark", file=sys.stderr)


def served_model(metadata: dict) -> dict:
    """What a server's metadata says it serves: ``policy`` (its name), ``model`` (what the act is,
    its content digest ``sha256`` included) and ``input_spec``; the recording keeps it."""
    return {k: metadata.get(k) for k in ("policy", "model", "input_spec")}


def model_identity(model: dict) -> dict:
    """What a drive checks it is driven by, of a ``served_model`` (or the metadata): the content
    digest of the model's params (``model.sha256``) and the input spec it reads. A name, a folder
    or a step says nothing of the weights behind it."""
    return {"sha256": (model.get("model") or {}).get("sha256"), "input_spec": model.get("input_spec")}


@dataclasses.dataclass
class Deployment:
    """What lasts over a whole ``deploy``, across its drives: the operator's signals and the
    ``model_identity`` every drive must be driven by (the first the server names)."""
    operator: Operator = dataclasses.field(default_factory=Operator)
    model: dict | None = None

    def adopt(self, metadata: dict) -> None:
        """The model the metadata names (``served_model``) becomes the deployment's, when it has
        none yet and the metadata names the model's content digest."""
        if self.model is None and isinstance(model_identity(metadata)["sha256"], str):
            self.model = served_model(metadata)


class Driver:
    """The robot loop of one drive: sensors -> safety checks -> server -> checks -> actuator.

    Args:
      client: the server's client (``connect`` gives its metadata: image size, waypoints).
      actuator: what executes commands (``serving.actuators.Actuator``).
      period_s: the decision period; frames, fixes and replies older than it are refused.
      max_step_m: waypoint 1 of each trajectory (the next decision's motion) is brought back to this
        arc length (``safety.clip_trajectory``).
      command_margin_s: a command stays valid for ``period_s`` plus this.
      limits: what a trajectory may hold (``safety.TrajectoryLimits``).
      max_reverse_m: most metres the commands of this drive may back the robot up, in all.
      max_heading_age_s: oldest heading driven on (default ``period_s``).
      dry_run: print the commands (``log``) and execute none.
      deployment: what the drive shares with the deployment's others: the operator's signals and
        the model (``served_model``) they are driven by (default: a deployment of this drive alone).
    """

    def __init__(self, client: PolicyClient, actuator, *, period_s: float = 0.5, max_step_m: float = 1.5,
                 command_margin_s: float = 0.25, limits: safety.TrajectoryLimits = safety.TrajectoryLimits(),
                 max_reverse_m: float = safety.MAX_REVERSE_M, max_heading_age_s: float | None = None,
                 dry_run: bool = False, log=None, deployment: Deployment | None = None):
        self.client, self.actuator, self.period_s, self.max_step_m = client, actuator, period_s, max_step_m
        self.command_margin_s, self.limits, self.dry_run = command_margin_s, limits, dry_run
        self.max_reverse_m = max_reverse_m
        self.max_heading_age_s = period_s if max_heading_age_s is None else max_heading_age_s
        self.log = log or (actuators_lib.LoggingActuator() if dry_run else None)
        self.decisions: list[Decision] = []
        self.contact_marks: set[int] = set()
        self.deployment = deployment or Deployment()
        self.reversed_m = 0.0                     # metres the drive's commands backed the robot up

    @property
    def model(self) -> dict | None:
        """The ``served_model`` the drive is driven by (None before the server named one)."""
        return self.deployment.model

    @property
    def operator(self) -> Operator:
        """The operator's signals (the deployment's)."""
        return self.deployment.operator

    @property
    def takeover(self) -> bool:
        """The operator has taken over (``Operator``)."""
        return self.operator.takeover

    def halt(self, reason: str) -> None:
        """Stops the robot (only logs it on a dry run)."""
        for target in (self.log,) if self.dry_run else (self.actuator, self.log):
            if target is not None:
                target.stop(reason)

    @property
    def counts(self) -> dict:
        """Decisions, stops, discarded late replies and missed ticks so far."""
        return {"decisions": len(self.decisions), "stops": sum(d.stop is not None for d in self.decisions),
                "late_replies": sum(d.late for d in self.decisions),
                "missed_ticks": sum(d.missed_ticks for d in self.decisions)}

    def step(self, reading: Reading, now: float, *, missed_ticks: int = 0) -> Decision:
        """One decision on ``reading`` at ``now`` (loop clock, seconds), ``missed_ticks`` skipped
        before it: the robot commanded or stopped, and the decision kept in ``decisions``."""
        decision = self._decide(len(self.decisions), reading, now, time.perf_counter())
        decision.missed_ticks = missed_ticks
        self.decisions.append(decision)
        return decision

    def _stopped(self, index: int, now: float, reason: str, **fields) -> Decision:
        self.halt(reason)
        return Decision(index, now, None, reason, **fields)

    def _sensor_problem(self, reading: Reading, now: float) -> str | None:
        """Why the sensors do not allow a decision at ``now`` (a missing or stale frame or fix,
        an unknown heading), or None."""
        if reading.images is None:
            return "camera: no frame"
        ages = now - np.asarray(reading.image_stamps, np.float64)
        if np.any(ages > self.period_s):
            worst = int(np.argmax(ages))
            return f"camera {recording.camera_name(worst)}: frame {ages[worst]:.2f} s old"
        if reading.gnss_pose is None:
            return "gnss: no fix"
        fix_age = now - reading.gnss_stamp
        if not math.isfinite(fix_age):
            return "gnss: fix of unknown age (no time stamp)"
        if fix_age > self.period_s:
            return f"gnss: fix {fix_age:.2f} s old"
        if not np.isfinite(reading.gnss_pose[2]):
            return "gnss: heading unknown (no motion, no HDT sentence, no --heading yet)"
        heading_age = fix_age if reading.heading_stamp is None else now - reading.heading_stamp
        if not heading_age <= self.max_heading_age_s:
            return (f"gnss: heading {heading_age:.2f} s old (over {self.max_heading_age_s:.2f} s: no HDT sentence, "
                    f"no fix moving since)")
        return None

    def _model_problem(self, metadata: dict) -> str | None:
        """Why the server's metadata may not be driven on: no content digest, or another model
        (``model_identity``) than the drive's. The connection is then dropped, so that the next
        decision reads the metadata of whatever serves by then."""
        identity = model_identity(metadata)
        self.deployment.adopt(metadata)
        problem = None
        if not isinstance(identity["sha256"], str):
            problem = "server: names no content digest of its model (model.sha256); cannot tell what would drive"
        elif identity != model_identity(self.model):
            ours = model_identity(self.model)["sha256"]
            what = "input spec" if identity["sha256"] == ours else "params"
            problem = (f"server: serves {metadata.get('policy')!r} (sha256 {identity['sha256'][:12]}), another "
                       f"{what} than the drive's model ({self.model['policy']!r}, sha256 {ours[:12]})")
        if problem is not None:
            self.client.close()
        return problem

    def _observation(self, reading: Reading, metadata: dict) -> dict:
        """What the server is sent: the frames at the metadata's image size, with their capture time."""
        return robot_observation(images=resize_images(reading.images[None], tuple(metadata["image_size"]))[0],
                                 gnss_pose=reading.gnss_pose, nav_route=reading.route,
                                 image_time=reading.capture_time, turns=turn_rows(reading.turns))

    def _decide(self, index: int, reading: Reading, now: float, started: float) -> Decision:
        if self.takeover:
            return Decision(index, now, None, None, takeover=True)
        problem = self._sensor_problem(reading, now)
        if problem is not None:
            return self._stopped(index, now, problem)
        # One budget for the whole exchange: what is left of the decision since the frames' capture.
        deadline = time.monotonic() + self.period_s - (now - reading.capture_s)
        try:
            metadata = self.client.connect(deadline)
            problem = self._model_problem(metadata)
            if problem is not None:
                return self._stopped(index, now, problem)
            observation = self._observation(reading, metadata)
            asked = time.perf_counter()
            trajectory = self.client.infer(observation, deadline)
            served = {"model_sha256": model_identity(self.model)["sha256"], "connection": self.client.connections,
                      "history_restarted": self.client.last_history_restarted}
        except RefusedError as e:
            self.halt(f"server: {e}")
            raise
        except TimeoutError as e:                 # the decision's time ran out: as late as a late reply
            return self._stopped(index, now, f"server: {e} within the decision ({self.period_s:.2f} s from "
                                 f"capture)", late=True)
        except (ConnectionError, ServerError) as e:
            return self._stopped(index, now, f"server: {e}")
        answered = time.perf_counter()
        round_trip = round(1e3 * (answered - asked), 3)
        timings = self.client.last_timings
        age = (now - reading.capture_s) + (answered - started)
        if age > self.period_s:
            return self._stopped(index, now, f"server: reply {age:.2f} s after capture, over one decision "
                                 f"({self.period_s:.2f} s): discarded", round_trip_ms=round_trip,
                                 server_timings_ms=timings, late=True, **served)
        problem = safety.trajectory_problem(trajectory, int(metadata["num_waypoints"]), self.limits)
        if problem is not None:
            return self._stopped(index, now, problem, round_trip_ms=round_trip, server_timings_ms=timings, **served)
        if self.takeover:                        # the operator took over while the server was asked
            return Decision(index, now, None, None, round_trip, timings, takeover=True, **served)
        trajectory = safety.clip_trajectory(trajectory, self.max_step_m)
        backwards = safety.reverse_m(trajectory)
        if self.reversed_m + backwards > self.max_reverse_m:
            return self._stopped(index, now, f"trajectory: backs up {backwards:.2f} m, over what is left of the "
                                 f"drive's {self.max_reverse_m:.2f} m of reversing (--max-reverse-m; "
                                 f"{self.reversed_m:.2f} m used)", round_trip_ms=round_trip,
                                 server_timings_ms=timings, **served)
        valid_for = self.period_s + self.command_margin_s
        if self.log is not None:
            self.log.command(trajectory, valid_for)
        if not self.dry_run:
            self.actuator.command(trajectory, valid_for)
        self.reversed_m += backwards
        return Decision(index, now, trajectory, None, round_trip, timings, **served)


# ----------------------------------------------------------------------------- signals and the loop

@contextlib.contextmanager
def _handled(handlers: dict):
    """``handlers`` {signal: handler} installed (main thread only), the previous ones back after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, h) for s, h in handlers.items()}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def interruptible():
    """While deploying: the first SIGINT, SIGTERM or SIGHUP (the terminal went away) raises
    ``Interrupted`` wherever the program is (between episodes too); later ones are ignored, so
    that the cleanup (stopping the robot, committing the recording) runs to its end."""
    raised = []

    def interrupt(signum, frame):
        if not raised:
            raised.append(signum)
            raise Interrupted(signum)

    return _handled({signal.SIGINT: interrupt, signal.SIGTERM: interrupt, signal.SIGHUP: interrupt})


def operator_signals(operator: Operator):
    """While deploying: SIGUSR1 marks a contact, SIGUSR2 toggles the operator's takeover
    (``Operator``), between drives too (where their default would kill the process)."""
    return _handled({signal.SIGUSR1: lambda *_: operator.mark_contact(),
                     signal.SIGUSR2: lambda *_: operator.toggle_takeover()})


@dataclasses.dataclass
class Clock:
    """The loop's time: ``now()`` seconds and ``wait_until(t)``. The default is the wall clock
    (``time.monotonic``); a simulated robot's clock only moves when it waits."""
    now: Callable[[], float] = time.monotonic
    wait_until: Callable[[float], None] = lambda t: time.sleep(max(t - time.monotonic(), 0.0))


class SimClock:
    """Simulated time: starts at 0 and jumps to each tick (a simulator waits for nobody)."""

    def __init__(self):
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def wait_until(self, t: float) -> None:
        self.t = max(self.t, t)


def drive(driver: Driver, read: Callable[[float], Reading], clock, *, max_decisions: int,
          finished: Callable[[], bool] = lambda: False, after: Callable[[Reading, Decision], None] = lambda r, d: None,
          ) -> str:
    """Runs decisions on the ``clock``'s ticks until ``finished()`` or ``max_decisions`` (0: no
    limit), skipping missed ticks; ``after(reading, decision)`` follows each. Whatever ends it
    (the end, an exception, ``Interrupted``), the robot is stopped first. Returns how it ended."""
    tick, missed, reason = clock.now(), 0, "interrupted"
    driver.operator.driver = driver
    try:
        with operator_signals(driver.operator):
            while not finished():
                if max_decisions and len(driver.decisions) >= max_decisions:
                    reason = "max_decisions"
                    break
                reading = read(tick)
                decision = driver.step(reading, clock.now(), missed_ticks=missed)
                after(reading, decision)
                tick, missed = safety.next_tick(tick, clock.now(), driver.period_s)
                clock.wait_until(tick)
            else:
                reason = "finished"
    except BaseException as e:
        reason = end_reason(e)
        raise
    finally:
        driver.operator.driver = None
        driver.halt(f"exit: {reason}")
    return reason


def end_reason(error: BaseException) -> str:
    """How a drive that raised ``error`` ended: ``signal: SIGTERM``, ``error: Type: message``."""
    return f"signal: {error}" if isinstance(error, Interrupted) else f"error: {type(error).__name__}: {error}"


@contextlib.contextmanager
def recorded_episode(recorder: Recorder | None, driver: Driver, route: np.ndarray, meta: dict, records: list[dict],
                     outcome: Callable[[], dict], terminal: Callable[[], bool]):
    """One episode's bookkeeping around its drive: the recording begun, and however the drive
    ends (``yield`` gives a list to put its end reason in), its ``outcome()`` with the driver's
    counts appended to ``records`` and the recording ended. A recording that fails to end is
    raised, unless the drive itself raised (then it is logged and the drive's error goes on)."""
    end, raised = ["interrupted"], False
    try:
        if recorder is not None:
            recorder.begin(route, {**meta, "model": driver.model})
        yield end
    except BaseException as e:
        end[0], raised = end_reason(e), True
        raise
    finally:
        records.append({**outcome(), **driver.counts, "end": end[0]})
        if recorder is not None:
            try:
                recorder.end(terminal=terminal(), reason=end[0], meta={**driver.counts, "model": driver.model})
            except RuntimeError as e:
                if not raised:
                    raise
                print(f"deploy: {e}", file=sys.stderr)


# ----------------------------------------------------------------------------- command line

def drive_sim(args, client: PolicyClient, records: list[dict], deployment: Deployment) -> None:
    """``--robot sim``: ``--episodes`` episodes from ``--seed``, each one robot; appends each
    episode's outcome to ``records`` as it ends (an interrupted one too)."""
    camera = render_lib.CameraConfig(height=args.image_size, width=args.image_size)
    config = env_lib.EnvConfig(task=args.task, split=args.split, route_noise=args.route_noise, camera=camera)
    period = 1.0 / args.rate_hz
    gnss = route = None
    if args.route:
        geo_route = geo.load_route(args.route)
        origin = _origin(args, geo_route)
        route = geo_route.enu(origin)
        if args.gnss:
            gnss = NmeaGnss(args.gnss, origin, lambda: 0.0, replay=True, initial_heading_deg=args.heading)
    metadata = _metadata(client)
    num_waypoints = metadata["num_waypoints"] if metadata else 8
    recorder = None
    if args.record and metadata is None:
        raise SystemExit(f"--record: the server at {args.server} is not reachable to read the policy's waypoints")
    if args.record:
        recorder = Recorder(args.record, recording.dataset_info(
            image_shapes=[(camera.height, camera.width)] * len(camera.azimuths), azimuths=camera.azimuths,
            hfov_deg=[camera.hfov_deg] * len(camera.azimuths), period_s=1.0 / config.decision_hz,
            num_waypoints=num_waypoints, image_codec=args.record_codec or "png"))
    try:
        for seed in range(args.seed, args.seed + args.episodes):
            _sim_episode(args, client, SimRobot(config, seed, num_waypoints=num_waypoints), period, route, gnss,
                         recorder, records, deployment)
    finally:
        if recorder is not None:
            recorder.close()


def _sim_episode(args, client, robot: SimRobot, period, route, gnss, recorder, records, deployment) -> None:
    """One simulated episode through the server; its outcome appended to ``records`` and its
    recording ended however the episode ends."""
    driver = _driver(args, client, robot, period, deployment)

    def read(now):
        reading = robot.read(now)
        if route is not None:
            reading.route, reading.turns = route
        if gnss is not None:
            reading.gnss_pose, reading.gnss_stamp, reading.heading_stamp = gnss.latest(now)
        return reading

    def after(reading, decision):
        pose = robot.true_pose
        if not driver.dry_run:
            robot.advance()
        if recorder is not None:
            recorder.add(reading, decision, true_pose=pose,
                         terms=robot.reward_terms() if robot.last is not None and not driver.dry_run else None)

    _reset(client)
    meta = {"seed": robot.seed, "max_step_m": args.max_step_m,
            "turns": turn_rows(route[1] if route is not None else None)}
    with recorded_episode(recorder, driver, route[0] if route is not None else robot.read(0.0).route, meta,
                          records, robot.record, lambda: robot.done) as end:
        end[0] = drive(driver, read, SimClock(), max_decisions=args.max_decisions, finished=lambda: robot.done,
                       after=after)


def drive_cameras(args, client: PolicyClient, records: list[dict], deployment: Deployment) -> None:
    """``--robot cameras``: real sensors at ``--rate-hz`` on the wall clock, ``--actuator`` executing;
    appends the drive's counts to ``records`` however it ends. Whatever was opened is closed and
    the actuator stopped on every path, a failure before the loop's start included."""
    if not (args.cameras and args.gnss and args.route):
        raise SystemExit("--robot cameras needs --cameras, --gnss and --route")
    period, clock = 1.0 / args.rate_hz, Clock()
    geo_route = geo.load_route(args.route)
    origin = _origin(args, geo_route)
    route, turns = geo_route.enu(origin)
    sources = args.cameras.split(",")
    fov = _camera_fov(args.camera_fov, len(sources))
    with contextlib.ExitStack() as opened:
        actuator = None
        if not args.dry_run:
            actuator = actuators_lib.Supervised(actuators_lib.load(args.actuator,
                                                                   actuators_lib.parse_options(args.actuator_option)))
            opened.callback(actuator.close)
            opened.callback(actuator.stop, "exit")
        cameras = []
        for source in sources:
            cameras.append(OpenCVCamera(source, clock.now))
            opened.callback(cameras[-1].close)
        gnss = NmeaGnss(args.gnss, origin, clock.now, replay=Path(args.gnss).is_file() and
                        not args.gnss.startswith("/dev/"), initial_heading_deg=args.heading)
        recorder = _camera_recorder(args, client, cameras, fov, period)
        if recorder is not None:
            opened.callback(recorder.close)
        _camera_loop(args, client, actuator, cameras, gnss, (route, turns), clock, recorder, records, deployment)


def _camera_recorder(args, client, cameras, fov, period) -> Recorder | None:
    if not args.record:
        return None
    metadata = _metadata(client)
    if metadata is None:
        raise SystemExit(f"--record: the server at {args.server} is not reachable to read the policy's cameras")
    deadline = time.monotonic() + 5.0
    while any(c.latest()[0] is None for c in cameras) and time.monotonic() < deadline:
        time.sleep(0.05)
    frames = [c.latest()[0] for c in cameras]
    if any(f is None for f in frames):
        raise SystemExit(f"--record: cameras {[c.source for c, f in zip(cameras, frames) if f is None]} gave no "
                         f"frame within 5 s")
    shape = stack_frames(frames).shape[1:3]
    return Recorder(args.record, recording.dataset_info(
        image_shapes=[shape] * len(cameras), azimuths=metadata["azimuths"][:len(cameras)], hfov_deg=fov,
        period_s=period, num_waypoints=metadata["num_waypoints"], image_codec=args.record_codec or "jpeg"))


def _camera_loop(args, client, actuator, cameras, gnss, route_turns, clock, recorder, records, deployment) -> None:
    route, turns = route_turns
    driver = _driver(args, client, actuator, 1.0 / args.rate_hz, deployment)

    def read(now: float) -> Reading:
        frames = [c.latest() for c in cameras]
        images = stack_frames([f for f, _ in frames]) if all(f is not None for f, _ in frames) else None
        pose, stamp, heading_stamp = gnss.latest(now)
        return Reading(images, np.array([s for _, s in frames]), pose, stamp, route, turns,
                       heading_stamp=heading_stamp)

    def after(reading, decision):
        if recorder is not None:
            recorder.add(reading, decision, contact=decision.index in driver.contact_marks)

    _reset(client)
    meta = {"route": str(args.route), "max_step_m": args.max_step_m, "turns": turn_rows(turns)}
    with recorded_episode(recorder, driver, route, meta, records, dict, lambda: False) as end:
        end[0] = drive(driver, read, clock, max_decisions=args.max_decisions, after=after)


def _driver(args, client, actuator, period, deployment: Deployment) -> Driver:
    """A drive's ``Driver``, bound to the deployment's model: the first drive's, or that of the
    server's metadata when the deployment knows none yet."""
    if deployment.model is None:
        metadata = _metadata(client)
        if metadata is not None:
            deployment.adopt(metadata)
    return Driver(client, actuator, period_s=period, max_step_m=args.max_step_m,
                  command_margin_s=args.command_margin_s, dry_run=args.dry_run,
                  limits=safety.TrajectoryLimits(max_backward_m=args.max_backward_m, max_reach_m=args.max_reach_m),
                  max_reverse_m=args.max_reverse_m, max_heading_age_s=args.max_heading_age_s, deployment=deployment)


def _camera_fov(text: str, cameras: int) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        values = []
    if len(values) == 1:
        values *= cameras
    if len(values) != cameras or not all(0 < v < 360 for v in values):
        raise SystemExit(f"--camera-fov: expected one horizontal field of view in degrees (0, 360) or one per "
                         f"camera ({cameras}), got {text!r}")
    return values


def _origin(args, route: geo.GeoRoute) -> geo.Origin:
    if not args.origin:
        return route.origin()
    try:
        parts = [float(v) for v in args.origin.split(",")]
    except ValueError:
        parts = []
    if len(parts) not in (2, 3) or not all(math.isfinite(v) for v in parts):
        raise SystemExit(f"--origin: expected LAT,LON[,ALT], got {args.origin!r}")
    return geo.Origin(*parts)


def _metadata(client: PolicyClient) -> dict | None:
    """The server's metadata, or None while it cannot be reached (a refusal is raised)."""
    try:
        return client.connect()
    except RefusedError:
        raise
    except (ConnectionError, TimeoutError):
        return None


def _reset(client: PolicyClient) -> None:
    """A new episode on the server. If that fails, the connection is dropped, so that the next
    one starts with an empty camera history (and the first decision reports the failure)."""
    try:
        client.reset()
    except RefusedError:
        raise
    except (ConnectionError, TimeoutError, ServerError):
        client.close()


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m urbanvla_jax.deploy", description=__doc__, allow_abbrev=False,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", required=True, help="ws://HOST:PORT of `python -m urbanvla_jax.serve`")
    p.add_argument("--token-file", default=None,
                   help="file holding the server's token (default: $URBANVLA_SERVE_TOKEN, or none)")
    p.add_argument("--robot", default="sim", choices=("sim", "cameras"))
    p.add_argument("--cameras", default="", help="front,left,right,rear: device index, video file or URL each")
    p.add_argument("--camera-fov", default="90", help="horizontal field of view, degrees: one, or one per camera")
    p.add_argument("--actuator", default="logging",
                   help=f"what executes commands on --robot cameras: 'logging' or an installed "
                        f"{actuators_lib.ENTRY_POINT_GROUP!r} entry point")
    p.add_argument("--actuator-option", action="append", default=[], metavar="KEY=VALUE",
                   help="keyword argument of the actuator (repeatable)")
    p.add_argument("--gnss", default="", help="NMEA serial device or log file")
    p.add_argument("--heading", type=cli.finite_float, default=None,
                   help="the robot's heading at the start, degrees clockwise from north (until the GNSS gives one)")
    p.add_argument("--route", default="", help="GPX or GeoJSON route (WGS-84)")
    p.add_argument("--origin", default="", help="LAT,LON[,ALT] of the ENU frame (default: the route's start)")
    p.add_argument("--rate-hz", type=cli.positive_float, default=2.0)
    p.add_argument("--command-margin-s", type=cli.non_negative_float, default=0.25,
                   help="a command expires one decision plus this many seconds after it is sent")
    p.add_argument("--max-step-m", type=cli.positive_float, default=env_lib.EnvConfig().max_step_m,
                   help="the next decision's motion (to waypoint 1) is cut to this arc length, metres")
    p.add_argument("--max-backward-m", type=cli.non_negative_float, default=safety.TrajectoryLimits.max_backward_m,
                   help="refuse a trajectory with a waypoint further behind the robot than this, metres")
    p.add_argument("--max-reach-m", type=cli.positive_float, default=safety.TrajectoryLimits.max_reach_m,
                   help="refuse a trajectory with a waypoint further away (|x| or |y|) than this, metres")
    p.add_argument("--max-reverse-m", type=cli.non_negative_float, default=safety.MAX_REVERSE_M,
                   help="most metres the commands of one drive may back the robot up, in all; past it a command "
                        "that backs up is refused (a stop)")
    p.add_argument("--max-heading-age-s", type=cli.positive_float, default=None,
                   help="oldest heading driven on, seconds (default: one decision): an HDT sentence, the course of "
                        "a fix moving at 0.3 m/s or more, or --heading from the drive's start")
    p.add_argument("--max-decisions", type=cli.non_negative_int, default=0,
                   help="stop after this many decisions (0: none)")
    p.add_argument("--dry-run", action="store_true", help="print the commands, execute none")
    p.add_argument("--record", default="", help="write the drive as a teleop episode dataset here")
    p.add_argument("--record-codec", default=None, choices=E.IMAGE_CODECS,
                   help="how --record stores frames (default: png for --robot sim, lossless like collected data; "
                        "jpeg for cameras: four 1080p frames take 0.45 s as png, 0.03 s as jpeg, "
                        "bench/record_frames.py)")
    p.add_argument("--json", default="", help="write the per-episode results here")
    p.add_argument("--task", default="pointnav", choices=env_lib.TASKS)
    p.add_argument("--split", default="test", choices=env_lib.SPLITS)
    p.add_argument("--route-noise", default="app", choices=env_lib.ROUTE_NOISES)
    p.add_argument("--seed", type=cli.non_negative_int, default=10_000)
    p.add_argument("--episodes", type=cli.positive_int, default=1)
    p.add_argument("--image-size", type=cli.positive_int, default=64)
    return p


def main(argv: Sequence[str] | None = None) -> list[dict]:
    """Drives; prints the per-episode summary (and writes ``--json``) however the drive ends.
    Raises ``SystemExit`` 130 / 143 after SIGINT / SIGTERM, once the robot is stopped and the
    recording committed."""
    p = parser()
    args = p.parse_args(argv)
    if args.dry_run and not args.max_decisions:
        p.error("--dry-run: needs --max-decisions (nothing moves, so no episode ends by itself)")
    if args.robot == "cameras":
        try:
            actuators_lib.parse_options(args.actuator_option)
        except ValueError as e:
            p.error(str(e))
        if args.actuator not in actuators_lib.available():
            p.error(f"--actuator: unknown actuator {args.actuator!r}; installed: {sorted(actuators_lib.available())}")
    try:
        token = read_token(args.token_file)
    except ValueError as e:
        p.error(str(e))
    client = PolicyClient(args.server, token=token, timeout_s=1.0 / args.rate_hz)
    records: list[dict] = []
    deployment = Deployment()
    try:
        with interruptible(), operator_signals(deployment.operator):
            (drive_sim if args.robot == "sim" else drive_cameras)(args, client, records, deployment)
    except Interrupted as e:
        raise SystemExit(SIGNAL_EXIT[e.signum]) from None
    except RefusedError as e:
        raise SystemExit(f"deploy: {e}") from None
    finally:
        client.close()
        _summarise(args, records)
    return records


def _summarise(args, records: list[dict]) -> None:
    summary = [{k: v for k, v in r.items() if not isinstance(v, np.ndarray)} for r in records]
    print(json.dumps(summary))
    if args.json:
        Path(args.json).write_text(json.dumps(summary, indent=1))
