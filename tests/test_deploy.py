"""The robot loop: safety stops, clipping, real-world routes and GNSS, the simulator through a server."""
import datetime
import io
import json
import math
import os
import signal
import socket
import time

import cv2
import jax
import numpy as np
import pymap3d
import pynmea2
import pytest

from tests.conftest import ObservedPolicy
from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import pipeline
from urbanvla_jax.evaluation import closed_loop
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.policy import registry
from urbanvla_jax.pytree import content_sha256
from urbanvla_jax.route import geo
from urbanvla_jax.serving import actuators, replay, robot, server
from urbanvla_jax.serving.client import PolicyClient
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import rollout as rollout_lib

ORIGIN = (48.1372, 11.5756, 520.0)          # a pavement in Munich
# The tiny run's params are random: its waypoints lie anywhere, behind the robot too. Where it
# must drive, the range checks are lifted (they have their own tests).
ANYWHERE = ["--max-backward-m", "1000", "--max-reach-m", "1000", "--max-reverse-m", "1000"]
UNCHECKED = robot.safety.TrajectoryLimits(max_backward_m=1000.0, max_reach_m=1000.0)
ANY_MOTION = {"limits": UNCHECKED, "max_reverse_m": 1000.0}


def _reading(now, **changes):
    values = dict(images=np.zeros((4, 64, 64, 3), np.uint8), image_stamps=np.full(4, now),
                  gnss_pose=np.zeros(3), gnss_stamp=now, route=np.array([[0.0, 0.0], [30.0, 0.0]]))
    return robot.Reading(**{**values, **changes})


class _Recording:
    def __init__(self):
        self.events = []

    def command(self, trajectory, valid_for_s):
        self.events.append(("command", trajectory, valid_for_s))

    def stop(self, reason):
        self.events.append(("stop", reason))


class _Spy(PolicyClient):
    """A client that keeps what it sends."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.sent = []

    def infer(self, observation, deadline=None):
        self.sent.append(observation)
        return super().infer(observation, deadline)


def test_stale_or_missing_sensors_stop_the_robot_before_asking_the_server():
    actuator = _Recording()
    nowhere = PolicyClient("ws://127.0.0.1:9", timeout_s=0.2)       # never reached
    driver = robot.Driver(nowhere, actuator, period_s=0.5)
    stamps = np.array([10.0, 10.0, 9.2, 10.0])
    cases = [(_reading(10.0, image_stamps=stamps), "camera right: frame 0.80 s old"),
             (_reading(10.0, gnss_pose=None), "gnss: no fix"),
             (_reading(10.0, gnss_stamp=9.3), "gnss: fix 0.70 s old"),
             (_reading(10.0, gnss_pose=np.array([1.0, 2.0, np.nan])),
              "gnss: heading unknown (no motion, no HDT sentence, no --heading yet)"),
             (_reading(10.0, images=None), "camera: no frame")]
    for reading, reason in cases:
        assert driver.step(reading, 10.0).stop == reason
    assert actuator.events == [("stop", reason) for _, reason in cases]
    assert driver.step(_reading(10.0), 10.0).stop.startswith("server:")        # fresh sensors, no server


def test_a_server_killed_mid_drive_stops_the_robot_within_a_decision_and_it_resumes(sft_run):
    # The server is down when the robot starts: its native 128x128 frames must still go out at the
    # policy's 64x64 once the server is there (the size is read from each connection's metadata).
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    client = _Spy(f"ws://127.0.0.1:{port}", timeout_s=0.5, backoff_s=(0.05, 0.1))
    actuator = _Recording()
    driver = robot.Driver(client, actuator, period_s=0.5, **ANY_MOTION)
    native = np.zeros((4, 128, 128, 3), np.uint8)
    assert driver.step(_reading(0.0, images=native), 0.0).stop.startswith("server:")
    thread = server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), port=port, max_batch=1).start_in_thread()
    time.sleep(0.2)                                                         # past the client's back-off
    decision = driver.step(_reading(0.5, images=native), 0.5)
    assert decision.stop is None and actuator.events[-1][0] == "command"
    assert client.sent[-1]["images"].shape == (4, 64, 64, 3)
    assert actuator.events[-1][2] == pytest.approx(0.75)                   # one decision + the margin
    thread.stop()
    decision = driver.step(_reading(1.0), 1.0)
    assert decision.stop.startswith("server:") and actuator.events[-1][0] == "stop"
    thread = server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), port=port, max_batch=1).start_in_thread()
    resumed = None
    for tick in range(3, 40):
        decision = driver.step(_reading(0.5 * tick), 0.5 * tick)
        if decision.stop is None:
            resumed = tick
            break
        time.sleep(0.05)
    thread.stop()
    client.close()
    assert resumed is not None and actuator.events[-1][0] == "command"


def test_evaluate_drives_the_simulator_through_a_running_server(served, sft_run):
    env = env_lib.EnvConfig(task="pointnav", split="test", route_noise="app",
                            camera=render_lib.CameraConfig(height=64, width=64))
    result = closed_loop.evaluate(env, f"remote:{served.url}", 2, seed=10, batch=2, show_progress=False)
    assert result["policy"] == f"remote:{served.url}" and [e["seed"] for e in result["per_episode"]] == [10, 11]
    # Decision by decision, the server answers what the policy computes here on the same observations
    # (the ends of two long closed loops are not compared: chaos amplifies the rounding of two paths).
    remote = ObservedPolicy(registry.make_policy(f"remote:{served.url}"))
    rollout_lib.run(env, [10], remote, max_steps=12)
    reference = policy_checkpoint.load_policy(sft_run[0])          # the server computes at batch 1
    reference.reset(1)
    assert len(remote.seen) == 12
    for observation, answered in remote.seen:
        np.testing.assert_allclose(reference(observation), answered, atol=1e-4)


def _nmea_walk(path, origin, *, seconds=4.0, speed=1.2):
    """A synthetic walk due north at ``speed`` m/s: GGA + RMC every 0.5 s."""
    lines = []
    for i in range(int(seconds / 0.5) + 1):
        t = datetime.time(12, 0, int(i * 0.5), int(1e6 * ((i * 0.5) % 1)))
        lat, lon, _ = pymap3d.enu2geodetic(0.0, speed * 0.5 * i, 0.0, *origin)
        lat_s = f"{int(lat):02d}{(lat % 1) * 60:07.4f}"
        lon_s = f"{int(lon):03d}{(lon % 1) * 60:07.4f}"
        stamp = t.strftime("%H%M%S.") + f"{t.microsecond // 10000:02d}"
        lines.append(str(pynmea2.GGA("GP", "GGA", (stamp, lat_s, "N", lon_s, "E", "1", "08", "0.9", "520.0", "M",
                                                    "47.0", "M", "", ""))))
        lines.append(str(pynmea2.RMC("GP", "RMC", (stamp, "A", lat_s, "N", lon_s, "E", f"{speed / 0.514444:.2f}",
                                                    "0.0", "161226", "", ""))))
    path.write_text("\n".join(lines) + "\n")


def _gpx(path, origin):
    """40 m north, then 20 m east; the app's route point at the corner says "Turn right"."""
    track = [pymap3d.enu2geodetic(0.0, float(n), 0.0, *origin) for n in range(0, 41, 4)]
    track += [pymap3d.enu2geodetic(float(e), 40.0, 0.0, *origin) for e in range(4, 21, 4)]
    corner = pymap3d.enu2geodetic(0.0, 40.0, 0.0, *origin)
    points = "".join(f'<trkpt lat="{la:.8f}" lon="{lo:.8f}"/>' for la, lo, _ in track)
    path.write_text(f'<?xml version="1.0"?><gpx version="1.1" creator="test" xmlns="http://www.topografix.com/GPX/1/1">'
                    f'<rte><rtept lat="{corner[0]:.8f}" lon="{corner[1]:.8f}"><name>Turn right</name></rtept></rte>'
                    f'<trk><trkseg>{points}</trkseg></trk></gpx>')


def test_geo_frames_by_hand(tmp_path):
    origin = geo.Origin(0.0, 0.0, 0.0)
    # On the equator, 0.001 deg of latitude is 110.574 m of WGS-84 meridian arc (1 deg: 110574.3 m).
    np.testing.assert_allclose(geo.to_enu(0.001, 0.0, 0.0, origin), [0.0, 110.574], atol=0.01)
    assert geo.course_to_yaw(90.0) == pytest.approx(0.0)             # east
    assert geo.course_to_yaw(0.0) == pytest.approx(math.pi / 2)      # north
    assert geo.course_to_yaw(180.0) == pytest.approx(-math.pi / 2)
    _gpx(tmp_path / "r.gpx", ORIGIN)
    route = geo.load_route(tmp_path / "r.gpx")
    xy, turns = route.enu(route.origin())
    np.testing.assert_allclose(xy[-1], [20.0, 40.0], atol=0.05)
    assert [t.direction for t in turns] == ["right"]
    np.testing.assert_allclose(turns[0].position_xy, [0.0, 40.0], atol=0.05)
    (tmp_path / "r.kml").write_text("<kml/>")
    with pytest.raises(ValueError, match="expected a .gpx or .geojson"):
        geo.load_route(tmp_path / "r.kml")
    bad = tmp_path / "bad.geojson"
    bad.write_text(json.dumps({"type": "FeatureCollection", "features": []}))
    with pytest.raises(ValueError, match="no LineString"):
        geo.load_route(bad)


def test_nmea_fixes_give_enu_poses_with_heading_from_the_course(tmp_path):
    _nmea_walk(tmp_path / "walk.nmea", ORIGIN)
    assert geo.parse_sentence("$GPGGA,garbage*00") == (None, None)
    gnss = robot.NmeaGnss(str(tmp_path / "walk.nmea"), geo.Origin(*ORIGIN), lambda: 0.0, replay=True)
    pose, stamp, heading_stamp = gnss.latest(2.0)
    assert stamp == pytest.approx(2.0)
    np.testing.assert_allclose(pose, [0.0, 2.4, math.pi / 2], atol=0.02)      # 2 s north at 1.2 m/s
    assert gnss.latest(-1.0) == (None, -math.inf, -math.inf)


def test_gpx_route_and_nmea_log_drive_the_sim_robot_dry_run(served, tmp_path, capsys):
    _gpx(tmp_path / "r.gpx", ORIGIN)
    _nmea_walk(tmp_path / "walk.nmea", ORIGIN, seconds=2.0)
    records = robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--route", str(tmp_path / "r.gpx"),
                           "--gnss", str(tmp_path / "walk.nmea"), "--dry-run", "--max-decisions", "8",
                           "--rate-hz", "0.05"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    commands = [line for line in lines if "command" in line]
    stops = [line for line in lines if "stop" in line]
    # Fixes from 0 to 2 s, decisions every 20 s: at 0 s and 20 s the newest fix is under one
    # decision old (0 s, 18 s), from 40 s on it is stale.
    assert len(commands) == 2 and all(np.shape(c["command"]) == (8, 3) for c in commands)
    assert [s["stop"] for s in stops] == [f"gnss: fix {age:.2f} s old" for age in range(38, 140, 20)] + [
        "exit: max_decisions"]
    assert records[0]["steps"] == 0 and records[0]["decisions"] == 8        # nothing executed


def test_a_recorded_drive_is_a_valid_teleop_dataset_the_rft_pipeline_reads(served, tmp_path, input_spec):
    root = tmp_path / "drive"
    # Seed 20 cut after 6 decisions (truncated), then seed 11 driven to its end (12 decisions, done).
    robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--seed", "20", "--max-decisions", "6",
                 "--rate-hz", "0.05", "--record", str(root)])
    records = robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--seed", "11", "--rate-hz", "0.05",
                          "--max-step-m", "1000", "--record", str(root)])
    E.validate(str(root))
    dataset = E.open_dataset(str(root))
    assert dataset.info.source == "teleop" and dataset.num_episodes == 2 and dataset.episode_length(0) == 6
    cut, ended = list(dataset.iter_episode(0)), list(dataset.iter_episode(1))
    assert not any(s.done for s in cut) and dataset.episodes[0]["meta"]["truncated"]
    assert dataset.episodes[0]["meta"]["end"] == "max_decisions"
    assert ended[-1].done and not any(s.done for s in ended[:-1]) and len(ended) == records[0]["steps"]
    assert dataset.episodes[1]["meta"]["truncated"] is False and dataset.episodes[1]["meta"]["end"] == "finished"
    assert dataset.episodes[1]["meta"]["model"]["policy"] == "checkpoint:tiny"
    # The simulator's own reward terms: collisions are its contacts, completion its progress.
    contacts = records[0]["contacts"].any(axis=1)
    assert [s.reward_terms.collision for s in ended] == contacts.tolist()
    assert sum(s.reward_terms.completion for s in ended) == pytest.approx(records[0]["route_completion"], abs=1e-5)
    config = pipeline.PipelineConfig(inputs=input_spec(num_frames=2, trajectory_scale=(8.0, 8.0, math.pi)),
                                     datasets=((str(root), 1.0),), mode="iql", batch_size=2, htl_probability=0.0,
                                     num_epochs=1, shuffle=False)
    batch = next(iter(pipeline.make_pipeline(config)))
    assert batch["reward"].shape == (2,) and batch["next_images"].shape == batch["images"].shape


def test_the_logging_actuator_prints_json():
    out = io.StringIO()
    logging_actuator = actuators.LoggingActuator(out)
    logging_actuator.stop("gnss: no fix")
    logging_actuator.command(np.array([[1.0, 0.25, 0.1]]), 0.75)
    assert [json.loads(line) for line in out.getvalue().splitlines()] == [
        {"stop": "gnss: no fix"}, {"command": [[1.0, 0.25, 0.1]], "valid_for_s": 0.75}]


def _videos(tmp_path, size, frames):
    """Four camera videos (MJPG, 10 fps) of ``frames`` frames of (H, W) ``size``, each its own grey ramp."""
    paths = []
    for c in range(4):
        path = tmp_path / f"camera{c}.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (size[1], size[0]))
        for f in range(frames):
            writer.write(np.full((*size, 3), (40 * c + 3 * f) % 256, np.uint8))
        writer.release()
        paths.append(str(path))
    return paths


def test_video_files_nmea_and_gpx_drive_the_camera_robot_dry_run(served, tmp_path, capsys):
    videos = _videos(tmp_path, (64, 64), frames=30)                  # 3 s per camera
    _gpx(tmp_path / "r.gpx", ORIGIN)
    _nmea_walk(tmp_path / "walk.nmea", ORIGIN, seconds=4.0)
    robot.main([*ANYWHERE, "--server", served.url, "--robot", "cameras", "--cameras", ",".join(videos),
                 "--gnss", str(tmp_path / "walk.nmea"), "--route", str(tmp_path / "r.gpx"), "--dry-run",
                 "--max-decisions", "4"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    commands = [line["command"] for line in lines if "command" in line]
    # The first decision may come before the cameras' first frames; then the robot drives.
    assert len(commands) >= 3 and all(np.shape(c) == (8, 3) for c in commands)
    stops = [line["stop"] for line in lines if "stop" in line]
    assert all("camera" in stop for stop in stops[:-1]) and stops[-1] == "exit: max_decisions"


class _Faulty:
    """The tiny policy behind a server, with a fault switched on by the test: NaN waypoints,
    (N, 2) trajectories, or a reply delayed by ``delay_s``."""

    def __init__(self, policy):
        self.policy, self.fault, self.delay_s = policy, None, 0.0
        self.spec, self.tokenizer, self.source = policy.spec, policy.tokenizer, getattr(policy, "source", {})

    def run(self, inputs):
        trajectories = np.asarray(self.policy.run(inputs))
        time.sleep(self.delay_s)
        if self.fault == "nan":
            return np.full_like(trajectories, np.nan)
        if self.fault == "shape":
            return trajectories[..., :2]
        return trajectories


@pytest.fixture(scope="module")
def faulty(sft_run):
    policy = _Faulty(policy_checkpoint.load_policy(sft_run[0]))
    thread = server.PolicyServer(policy, name="checkpoint:faulty", port=0, max_batch=1).start_in_thread()
    yield thread, policy
    thread.stop()


class _SimRobots:
    """Every ``SimRobot`` ``robot.main`` builds, with optional faults: cameras whose frames stop
    arriving after ``frozen_after_s`` (loop clock), frames captured ``capture_lag_s`` before the
    tick, and ``on_advance(t)`` called as each decision passes (to send signals mid-drive)."""

    def __init__(self, monkeypatch, *, frozen_after_s=math.inf, capture_lag_s=0.0, on_advance=None):
        self.built = []
        outer = self

        class Robot(robot.SimRobot):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                outer.built.append(self)

            def read(self, now):
                reading = super().read(now)
                reading.image_stamps = np.full(len(reading.images), min(now, frozen_after_s) - capture_lag_s)
                return reading

            def advance(self):
                super().advance()
                if on_advance is not None:
                    on_advance(self.rollout.t)

        monkeypatch.setattr(robot, "SimRobot", Robot)


FAULTS = {
    # fault: (policy fault, delay s, rate Hz, robot faults, what every decision's stop reason says)
    "nan": ("nan", 0.0, 0.05, {}, "trajectory: waypoint 0 is not finite"),
    "shape": ("shape", 0.0, 0.05, {}, "trajectory: expected (8, 3) floats, got (8, 2)"),
    "timeout": (None, 1.0, 2.0, {}, "no reply in time"),
    # Frames 0.9 s old when the tick reads them leave 0.1 s of the decision: a 0.3 s reply is late.
    "late": (None, 0.3, 1.0, {"capture_lag_s": 0.9}, "no reply in time within the decision (1.00 s from capture)"),
    "camera": (None, 0.0, 0.05, {"frozen_after_s": -1.0}, "camera front: frame "),
}


@pytest.mark.parametrize("name", list(FAULTS))
def test_a_fault_stops_the_robot_every_decision_and_the_recording_keeps_each_step(faulty, tmp_path, monkeypatch,
                                                                                 name):
    thread, policy = faulty
    fault, delay, rate, robot_faults, reason = FAULTS[name]
    robots = _SimRobots(monkeypatch, **robot_faults)
    policy.fault, policy.delay_s = fault, delay
    try:
        records = robot.main([*ANYWHERE, "--server", thread.url, "--robot", "sim", "--seed", "30",
                              "--max-decisions", "4",
                              "--rate-hz", str(rate), "--record", str(tmp_path / "drive")])
    finally:
        policy.fault, policy.delay_s = None, 0.0
    events = robots.built[0].events
    # The camera fault: the first decision's frames are 1 s old, the next ones over a decision (20 s).
    first = 1 if name == "camera" else 0
    stops = events[first:-1]
    assert len(stops) == 4 - first and all(kind == "stop" and reason in why for _, kind, why in stops)
    assert events[-1][1:] == ("stop", "exit: max_decisions")
    late = name in ("late", "timeout")
    assert records[0]["stops"] == 4 - first and records[0]["late_replies"] == (4 if late else 0)
    dataset = E.open_dataset(str(tmp_path / "drive"))
    meta = dataset.episodes[0]["meta"]
    assert dataset.episode_length(0) == 4 and meta["truncated"] and meta["end"] == "max_decisions"
    assert all(reason in s["stop"] for s in meta[E.STEP_EXTRAS][first:])
    assert [s["late"] for s in meta[E.STEP_EXTRAS]] == [late] * 4
    assert all(not np.any(s.action) for s in list(dataset.iter_episode(0))[first:])


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_a_signal_mid_drive_stops_the_robot_and_commits_the_recording(served, tmp_path, monkeypatch, signum, capsys):
    before = signal.getsignal(signum)

    def send(t):
        if t == 3:
            os.kill(os.getpid(), signum)
    robots = _SimRobots(monkeypatch, on_advance=send)
    with pytest.raises(SystemExit) as exited:
        robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--seed", "31",
                "--episodes", "2", "--rate-hz", "0.05",
                    "--record", str(tmp_path / "drive")])
    name = signal.Signals(signum).name
    assert exited.value.code == {signal.SIGINT: 130, signal.SIGTERM: 143}[signum]
    assert len(robots.built) == 1 and robots.built[0].events[-1][1:] == ("stop", f"exit: signal: {name}")
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary[0]["end"] == f"signal: {name}" and summary[0]["decisions"] == 3
    E.validate(str(tmp_path / "drive"))
    dataset = E.open_dataset(str(tmp_path / "drive"))
    meta = dataset.episodes[0]["meta"]
    # Decisions 0 and 1 are on disk; the signal came while decision 2 was being executed.
    assert dataset.num_episodes == 1 and dataset.episode_length(0) == 2
    assert meta["truncated"] and meta["end"] == f"signal: {name}"
    assert signal.getsignal(signum) is before                # the loop's handlers are gone


def test_an_operator_takeover_stops_the_robot_at_once_and_the_loop_commands_nothing(served, sft_run, tmp_path,
                                                                                   monkeypatch, capsys):
    def toggle(t):
        if t in (2, 4):
            os.kill(os.getpid(), signal.SIGUSR2)
    robots = _SimRobots(monkeypatch, on_advance=toggle)
    robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--seed", "32",
                "--max-decisions", "6", "--rate-hz", "0.05",
                "--max-step-m", "1000", "--record", str(tmp_path / "drive")])
    kinds = [(t, kind, why) for t, kind, why in robots.built[0].events]
    assert [k for _, k, _ in kinds] == ["command", "command", "stop", "command", "command", "stop"]
    # The stop came with the signal, while decision 1 was executing (simulator step 2), not a decision later.
    assert kinds[2] == (2, "stop", "operator: took over") and kinds[-1][2] == "exit: max_decisions"
    steps = E.open_dataset(str(tmp_path / "drive")).episodes[0]["meta"][E.STEP_EXTRAS]
    assert [s["takeover"] for s in steps] == [False, False, True, True, False, False]
    # Replayed, the policy sees only what the server saw (no frames of the takeover): the same commands.
    capsys.readouterr()
    summary = replay.main([str(tmp_path / "drive"), "--policy", f"checkpoint:{sft_run[0]}"])
    assert summary["policy"]["compared_decisions"] == 4 and summary["policy"]["max_waypoint_gap_m"] < 1e-4


def _standing_nmea(path, origin, seconds=200):
    lines = []
    lat, lon, _ = origin
    lat_s, lon_s = f"{int(lat):02d}{(lat % 1) * 60:07.4f}", f"{int(lon):03d}{(lon % 1) * 60:07.4f}"
    for i in range(0, seconds, 10):
        stamp = datetime.time(12, i // 60, i % 60).strftime("%H%M%S.00")
        lines.append(str(pynmea2.RMC("GP", "RMC", (stamp, "A", lat_s, "N", lon_s, "E", "0.00", "271.0", "161226", "",
                                                    ""))))
    path.write_text("\n".join(lines) + "\n")


def test_an_unknown_heading_does_not_drive_until_the_user_gives_one(served, tmp_path, monkeypatch):
    _gpx(tmp_path / "r.gpx", ORIGIN)
    _standing_nmea(tmp_path / "standing.nmea", ORIGIN)
    common = [*ANYWHERE, "--server", served.url, "--robot", "sim", "--route", str(tmp_path / "r.gpx"), "--gnss",
              str(tmp_path / "standing.nmea"), "--max-decisions", "3", "--rate-hz", "0.1"]
    robots = _SimRobots(monkeypatch)
    robot.main(common + ["--record", str(tmp_path / "drive")])
    events = robots.built[0].events
    assert [(kind, why.split(" (")[0]) for _, kind, why in events] == [("stop", "gnss: heading unknown")] * 3 + [
        ("stop", "exit: max_decisions")]
    dataset = E.open_dataset(str(tmp_path / "drive"))              # recorded, without the GNSS poses it had not
    steps = list(dataset.iter_episode(0))
    assert len(steps) == 3 and all(s.gnss_pose is None for s in steps)
    robot.main(common + ["--heading", "0"])                    # facing north, as the route starts
    # The heading given at the start is as old as the drive: at 0.1 Hz it drives two decisions
    # (0 and 10 s old), then the log's standing fixes give none newer.
    assert [(kind, why.split(" (")[0]) for _, kind, why in robots.built[1].events] == [
        ("command", ""), ("command", ""), ("stop", "gnss: heading 20.00 s old"), ("stop", "exit: max_decisions")]


def test_a_plugged_in_actuator_drives_the_camera_robot_and_is_stopped_at_the_end(served, tmp_path,
                                                                                  install_actuator):
    install_actuator("test_base", "EVENTS = []\n"
                     "class Base:\n"
                     "    def __init__(self, label='?'):\n        self.label = label\n"
                     "    def command(self, trajectory, valid_for_s):\n"
                     "        EVENTS.append(('command', self.label, valid_for_s))\n"
                     "    def stop(self, reason):\n        EVENTS.append(('stop', self.label, reason))\n")
    videos = _videos(tmp_path, (96, 128), frames=40)
    _gpx(tmp_path / "r.gpx", ORIGIN)
    _nmea_walk(tmp_path / "walk.nmea", ORIGIN, seconds=5.0)
    robot.main([*ANYWHERE, "--server", served.url, "--robot", "cameras", "--cameras", ",".join(videos), "--gnss",
                str(tmp_path / "walk.nmea"), "--route", str(tmp_path / "r.gpx"), "--actuator", "test_base",
                "--actuator-option", "label=left-base", "--max-decisions", "4", "--record", str(tmp_path / "drive"),
                "--camera-fov", "120"])
    import test_base
    commands = [e for e in test_base.EVENTS if e[0] == "command"]
    assert len(commands) >= 2 and all(e[1:] == ("left-base", 0.75) for e in commands)
    assert test_base.EVENTS[-1][0] == "stop" and test_base.EVENTS[-1][2].startswith("exit")
    dataset = E.open_dataset(str(tmp_path / "drive"))              # native frames, the given field of view
    assert [(c.height, c.width, c.hfov_deg) for c in dataset.info.cameras] == [(96, 128, 120.0)] * 4
    assert next(dataset.iter_episode(0)).images.shape == (4, 96, 128, 3)
    with pytest.raises(SystemExit):
        robot.main([*ANYWHERE, "--server", served.url, "--robot", "cameras", "--cameras", ",".join(videos), "--gnss",
                    str(tmp_path / "walk.nmea"), "--route", str(tmp_path / "r.gpx"), "--actuator", "os:system"])


def test_a_recorded_drive_replays_through_its_policy_and_as_a_video(served, sft_run, tmp_path, capsys):
    root = tmp_path / "drive"
    robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--seed", "33",
                "--max-decisions", "5", "--rate-hz", "0.05",
                "--record", str(root)])
    capsys.readouterr()
    summary = replay.main([str(root), "--policy", f"checkpoint:{sft_run[0]}", "--video", str(tmp_path / "d.mp4")])
    # The same checkpoint at batch 1, fed the recorded frames at their capture times: what the robot executed.
    assert summary["decisions"] == 5 and summary["policy"]["compared_decisions"] == 5
    assert summary["policy"]["max_waypoint_gap_m"] < 1e-4 and summary["truncated"] is True
    video = cv2.VideoCapture(summary["video"])
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == 5 and video.read()[0]
    video.release()
    other = replay.main([str(root), "--policy", "remote:" + served.url])       # through the server: the same
    assert other["policy"]["max_waypoint_gap_m"] < 1e-4
    with pytest.raises(SystemExit):
        replay.main([str(root), "--policy", "expert"])                 # needs the simulator's privileged state
    with pytest.raises(ValueError, match=r"--episode: expected 0\.\.0, got 3"):   # one line from the command
        replay.main([str(root), "--episode", "3", "--video", str(tmp_path / "x.mp4")])


def test_a_server_killed_mid_drive_of_the_sim_robot_stops_it_until_the_end(sft_run, tmp_path, monkeypatch):
    thread = server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), name="checkpoint:tiny", port=0,
                                 max_batch=1).start_in_thread()

    def kill(t):
        if t == 2:
            thread.stop()
    robots = _SimRobots(monkeypatch, on_advance=kill)
    records = robot.main([*ANYWHERE, "--server", thread.url, "--robot", "sim", "--seed", "34", "--max-decisions", "5",
                          "--rate-hz", "2", "--record", str(tmp_path / "drive")])
    events = robots.built[0].events
    assert [kind for _, kind, _ in events] == ["command", "command", "stop", "stop", "stop", "stop"]
    assert all(why.startswith("server: ") for _, _, why in events[2:5]) and events[-1][2] == "exit: max_decisions"
    assert records[0]["stops"] == 3
    meta = E.open_dataset(str(tmp_path / "drive")).episodes[0]["meta"]
    assert [s["stop"] is None for s in meta[E.STEP_EXTRAS]] == [True, True, False, False, False]
    assert meta["model"]["policy"] == "checkpoint:tiny" and meta["model"]["model"]["kind"] == "checkpoint"


def test_the_loop_skips_the_ticks_a_stall_missed():
    class Stalling:
        """A driver whose third decision takes 1.3 decisions (0.65 s) of the clock."""
        period_s, decisions, halted, operator = 0.5, [], [], robot.Operator()

        def step(self, reading, now, *, missed_ticks=0):
            self.decisions.append((now, missed_ticks))
            if len(self.decisions) == 3:
                clock.t += 0.65
            return None

        def halt(self, reason):
            self.halted.append(reason)

    clock, driver = robot.SimClock(), Stalling()
    assert robot.drive(driver, lambda t: None, clock, max_decisions=5) == "max_decisions"
    # Ticks at 0, 0.5, 1.0; the stall runs to 1.65, so 1.5 is skipped and the loop goes on at 2.0.
    assert driver.decisions == [(0.0, 0), (0.5, 0), (1.0, 0), (2.0, 1), (2.5, 0)]
    assert driver.halted == ["exit: max_decisions"]


def test_a_refused_token_exits_with_the_reason_before_driving(sft_run, tmp_path, capsys):
    thread = server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), name="checkpoint:tiny", port=0,
                                 token="right", max_batch=1).start_in_thread()
    (tmp_path / "token").write_text("wrong\n")
    try:
        with pytest.raises(SystemExit, match="the server refused the token"):
            robot.main([*ANYWHERE, "--server", thread.url, "--token-file", str(tmp_path / "token"), "--robot", "sim",
                        "--seed", "35", "--max-decisions", "3"])
    finally:
        thread.stop()
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1]) == []          # refused before driving


def test_a_server_restarted_on_other_weights_of_the_same_run_and_step_is_not_driven_on_until_the_model_is_back(
        sft_run):
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    ours = policy_checkpoint.load_policy(sft_run[0])
    params = jax.tree.map(lambda x: x + 0.01, ours.params)
    # The same run folder and step, the same name: only the weights differ.
    theirs = policy_checkpoint.CheckpointPolicy(ours.record, params,
                                                source={**ours.source, "sha256": content_sha256(params)})

    def serving(policy):
        return server.PolicyServer(policy, name="checkpoint:tiny", port=port, max_batch=1).start_in_thread()

    def until_driven(driver, start):
        decisions = []
        for tick in range(start, start + 40):
            decisions.append(driver.step(_reading(2.0 * tick), 2.0 * tick))
            if decisions[-1].stop is None:
                break
            time.sleep(0.05)
        return decisions

    client = PolicyClient(f"ws://127.0.0.1:{port}", timeout_s=2.0, backoff_s=(0.05, 0.1))
    actuator = _Recording()
    driver = robot.Driver(client, actuator, period_s=2.0, **ANY_MOTION)
    thread = serving(ours)
    try:
        first = driver.step(_reading(0.0), 0.0)
        thread.stop()
        thread = serving(theirs)
        refused = []
        for t in range(1, 5):
            refused.append(driver.step(_reading(2.0 * t), 2.0 * t))
            time.sleep(0.15)                                        # past the client's back-off
        thread.stop()
        thread = serving(ours)
        resumed = until_driven(driver, 5)
    finally:
        thread.stop()
        client.close()
    digest = ours.source["sha256"]
    assert first.stop is None and first.model_sha256 == digest and first.connection == 1
    assert all(d.stop is not None and d.trajectory is None for d in refused)
    # The first decision may find the dropped connection; every later one names the other weights.
    assert all(d.stop is not None for d in refused), [d.stop for d in refused]
    assert all(d.stop.startswith(f"server: serves 'checkpoint:tiny' (sha256 {content_sha256(params)[:12]}), "
                                 f"another params than the drive's model") for d in refused[1:])
    assert resumed[-1].stop is None and resumed[-1].model_sha256 == digest
    assert [e[0] for e in actuator.events].count("command") == 2


def test_sigterm_mid_drive_of_the_camera_robot_stops_its_actuator_and_commits_the_recording(served, tmp_path,
                                                                                           install_actuator):
    install_actuator("term_base", "import os, signal, time\nEVENTS = []\n"
                     "class Base:\n"
                     "    def command(self, trajectory, valid_for_s):\n"
                     "        EVENTS.append(('command', time.monotonic()))\n"
                     "        if len([e for e in EVENTS if e[0] == 'command']) == 2:\n"
                     "            os.kill(os.getpid(), signal.SIGTERM)\n"
                     "    def stop(self, reason):\n        EVENTS.append(('stop', time.monotonic(), reason))\n")
    videos = _videos(tmp_path, (64, 64), frames=60)
    _gpx(tmp_path / "r.gpx", ORIGIN)
    _nmea_walk(tmp_path / "walk.nmea", ORIGIN, seconds=8.0)
    with pytest.raises(SystemExit) as exited:
        robot.main([*ANYWHERE, "--server", served.url, "--robot", "cameras", "--cameras", ",".join(videos), "--gnss",
                    str(tmp_path / "walk.nmea"), "--route", str(tmp_path / "r.gpx"), "--actuator", "term_base",
                    "--record", str(tmp_path / "drive")])
    import term_base
    assert exited.value.code == 143
    signalled = [e for e in term_base.EVENTS if e[0] == "command"][1][1]
    stops = [e for e in term_base.EVENTS if e[0] == "stop"]
    assert stops[0][2] == "exit: signal: SIGTERM" and stops[0][1] - signalled < 0.5      # within one decision
    dataset = E.open_dataset(str(tmp_path / "drive"))
    meta = dataset.episodes[0]["meta"]
    assert meta["truncated"] and meta["end"] == "signal: SIGTERM" and dataset.episode_length(0) >= 1
