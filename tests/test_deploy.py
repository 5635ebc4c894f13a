"""The robot loop: safety stops, clipping, real-world routes and GNSS, the simulator through a server."""
import datetime
import io
import json
import math

import cv2
import numpy as np
import pymap3d
import pynmea2
import pytest

from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import pipeline
from urbanvla_jax.evaluation import closed_loop
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.route import geo
from urbanvla_jax.serving import robot, server
from urbanvla_jax.serving.client import PolicyClient
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib

ORIGIN = (48.1372, 11.5756, 520.0)          # a pavement in Munich


@pytest.fixture(scope="module")
def served(sft_run):
    thread = server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), name="checkpoint:tiny",
                                port=0, max_batch=1).start_in_thread()
    yield thread
    thread.stop()


def test_clip_trajectory_by_hand():
    # 1 m straight, then 1 m to the left: cut at 1.5 m, halfway up the second leg.
    trajectory = np.array([[1.0, 0.0, 0.0], [1.0, 1.0, 1.57], [1.0, 2.0, 1.57]])
    np.testing.assert_allclose(robot.clip_trajectory(trajectory, 1.5),
                               [[1.0, 0.0, 0.0], [1.0, 0.5, 1.57], [1.0, 0.5, 1.57]], atol=1e-6)
    short = np.array([[0.5, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(robot.clip_trajectory(short, 1.5), short)


def _reading(now, **changes):
    values = dict(images=np.zeros((4, 64, 64, 3), np.uint8), image_stamps=np.full(4, now),
                  gnss_pose=np.zeros(3), gnss_stamp=now, route=np.array([[0.0, 0.0], [30.0, 0.0]]))
    return robot.Reading(**{**values, **changes})


class _Recording:
    def __init__(self):
        self.events = []

    def command(self, trajectory):
        self.events.append(("command", trajectory))

    def stop(self, reason):
        self.events.append(("stop", reason))


def test_stale_or_missing_sensors_stop_the_robot_before_asking_the_server():
    actuator = _Recording()
    nowhere = PolicyClient("ws://127.0.0.1:9", timeout_s=0.2)       # never reached
    driver = robot.Driver(nowhere, actuator, period_s=0.5)
    stamps = np.array([10.0, 10.0, 9.2, 10.0])
    cases = [(_reading(10.0, image_stamps=stamps), "camera right: frame 0.80 s old"),
             (_reading(10.0, gnss_pose=None), "gnss: no fix"),
             (_reading(10.0, gnss_stamp=9.3), "gnss: fix 0.70 s old"),
             (_reading(10.0, images=None), "camera: no frame")]
    for reading, reason in cases:
        assert driver.step(reading, 10.0).stop == reason
    assert actuator.events == [("stop", reason) for _, reason in cases]
    assert driver.step(_reading(10.0), 10.0).stop.startswith("server:")        # fresh sensors, no server


def test_a_server_killed_mid_drive_stops_the_robot_within_a_decision_and_it_resumes(sft_run):
    thread = server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), port=0, max_batch=1).start_in_thread()
    port = thread.server.port
    client = PolicyClient(thread.url, timeout_s=30.0, backoff_s=(0.05, 0.1))
    client.reset()
    actuator = _Recording()
    driver = robot.Driver(client, actuator, period_s=0.5)
    assert driver.step(_reading(0.0), 0.0).stop is None                    # compiled, commanded
    client.timeout_s = 0.5
    thread.stop()
    decision = driver.step(_reading(0.5), 0.5)
    assert decision.stop.startswith("server:") and actuator.events[-1][0] == "stop"
    thread = server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), port=port, max_batch=1).start_in_thread()
    client.timeout_s = 30.0
    resumed = None
    for tick in range(2, 40):
        decision = driver.step(_reading(0.5 * tick), 0.5 * tick)
        if decision.stop is None:
            resumed = tick
            break
    thread.stop()
    client.close()
    assert resumed is not None and actuator.events[-1][0] == "command"


def test_sim_through_the_server_equals_in_process_evaluate(served, sft_run):
    seeds = [10, 11, 12]
    # A 20 s reply budget (the sim's clock is simulated). The untrained policy's paths are longer
    # than 1.5 m and the env executes only 1.5 m of them; cutting them (the default) changes that
    # motion by ~1e-6 m, which an untrained policy's zigzag amplifies, so the cut is lifted here.
    records = robot.main(["--server", served.url, "--robot", "sim", "--seed", "10", "--episodes", "3",
                           "--rate-hz", "0.05", "--max-step-m", "1000"])
    env = env_lib.EnvConfig(task="pointnav", split="test", route_noise="app",
                            camera=render_lib.CameraConfig(height=64, width=64))
    # The server computes each robot at batch 1; XLA's CPU matmuls round differently at other batch
    # sizes, so the in-process reference runs each episode at batch 1 too.
    reference = policy_checkpoint.load_policy(sft_run[0])
    expected = [closed_loop.rollout(env, [seed], reference)[0] for seed in seeds]
    for got, want in zip(records, expected):
        assert got["seed"] == want["seed"] and got["steps"] == want["steps"] and got["stops"] == 0
        assert got["route_completion"] == pytest.approx(want["route_completion"], abs=1e-6)
        assert got["driven_length_m"] == pytest.approx(want["driven_length_m"], abs=1e-4)


def test_evaluate_drives_the_simulator_through_a_running_server(served, sft_run):
    env = env_lib.EnvConfig(task="pointnav", split="test", route_noise="app",
                            camera=render_lib.CameraConfig(height=64, width=64))
    result = closed_loop.evaluate(env, f"remote:{served.url}", 2, seed=10, batch=2, show_progress=False)
    assert result["policy"] == f"remote:{served.url}" and [e["seed"] for e in result["per_episode"]] == [10, 11]
    reference = policy_checkpoint.load_policy(sft_run[0])          # the server computes at batch 1
    for got, seed in zip(result["per_episode"], [10, 11]):
        want = closed_loop.rollout(env, [seed], reference)[0]
        assert got["steps"] == want["steps"]
        assert got["rc"] == pytest.approx(min(max(want["route_completion"], 0.0), 1.0), abs=1e-6)
        assert got["driven_length_m"] == pytest.approx(want["driven_length_m"], abs=1e-4)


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
    assert geo.parse_fix("$GPGGA,garbage*00") is None
    gnss = robot.NmeaGnss(str(tmp_path / "walk.nmea"), geo.Origin(*ORIGIN), lambda: 0.0, replay=True)
    pose, stamp = gnss.latest(2.0)
    assert stamp == pytest.approx(2.0)
    np.testing.assert_allclose(pose, [0.0, 2.4, math.pi / 2], atol=0.02)      # 2 s north at 1.2 m/s
    assert gnss.latest(-1.0) == (None, -math.inf)


def test_gpx_route_and_nmea_log_drive_the_sim_robot_dry_run(served, tmp_path, capsys):
    _gpx(tmp_path / "r.gpx", ORIGIN)
    _nmea_walk(tmp_path / "walk.nmea", ORIGIN, seconds=2.0)
    records = robot.main(["--server", served.url, "--robot", "sim", "--route", str(tmp_path / "r.gpx"),
                           "--gnss", str(tmp_path / "walk.nmea"), "--dry-run", "--max-decisions", "8",
                           "--rate-hz", "0.05"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    commands = [line for line in lines if "command" in line]
    stops = [line for line in lines if "stop" in line]
    # Fixes from 0 to 2 s, decisions every 20 s: at 0 s and 20 s the newest fix is under one
    # decision old (0 s, 18 s), from 40 s on it is stale.
    assert len(commands) == 2 and all(np.shape(c["command"]) == (8, 3) for c in commands)
    assert [s["stop"] for s in stops] == [f"gnss: fix {age:.2f} s old" for age in range(38, 140, 20)]
    assert records[0]["steps"] == 0 and records[0]["decisions"] == 8        # nothing executed


def test_a_recorded_drive_is_a_valid_teleop_dataset_the_rft_pipeline_reads(served, tmp_path, input_spec):
    root = tmp_path / "drive"
    robot.main(["--server", served.url, "--robot", "sim", "--seed", "20", "--max-decisions", "6",
                 "--rate-hz", "0.05", "--record", str(root)])
    E.validate(str(root))
    dataset = E.open_dataset(str(root))
    assert dataset.info.source == "teleop" and dataset.num_episodes == 1 and dataset.episode_length(0) == 6
    steps = list(dataset.iter_episode(0))
    assert steps[-1].done and not any(s.done for s in steps[:-1])
    completion = sum(s.reward_terms.completion for s in steps)
    assert 0.0 <= completion <= 1.0
    config = pipeline.PipelineConfig(inputs=input_spec(num_frames=2, trajectory_scale=(8.0, 8.0, math.pi)),
                                     datasets=((str(root), 1.0),), mode="iql", batch_size=2, htl_probability=0.0,
                                     num_epochs=1, shuffle=False)
    batch = next(iter(pipeline.make_pipeline(config)))
    assert batch["reward"].shape == (2,) and batch["next_images"].shape == batch["images"].shape


def test_the_logging_actuator_prints_json():
    out = io.StringIO()
    robot.LoggingActuator(out).stop("gnss: no fix")
    assert json.loads(out.getvalue()) == {"stop": "gnss: no fix"}


def test_video_files_nmea_and_gpx_drive_the_camera_robot_dry_run(served, tmp_path, capsys):
    videos = []
    for c in range(4):                                   # 3 s of 10 fps video per camera
        path = tmp_path / f"camera{c}.avi"
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (64, 64))
        for f in range(30):
            writer.write(np.full((64, 64, 3), (40 * c + 3 * f) % 256, np.uint8))
        writer.release()
        videos.append(str(path))
    _gpx(tmp_path / "r.gpx", ORIGIN)
    _nmea_walk(tmp_path / "walk.nmea", ORIGIN, seconds=4.0)
    robot.main(["--server", served.url, "--robot", "cameras", "--cameras", ",".join(videos),
                 "--gnss", str(tmp_path / "walk.nmea"), "--route", str(tmp_path / "r.gpx"), "--dry-run",
                 "--max-decisions", "4"])
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.startswith("{")]
    commands = [line["command"] for line in lines if "command" in line]
    # The first decision may come before the cameras' first frames; then the robot drives.
    assert len(commands) >= 3 and all(np.shape(c) == (8, 3) for c in commands)
    assert all("camera" in line["stop"] for line in lines if "stop" in line)
