"""The robot loop's parts without a server: trajectory checks, the tick schedule, the command
watchdog, actuator plug-ins, GNSS heading, and recordings that survive an interrupted writer."""
import datetime
import math
import threading
import time

import jax.numpy as jnp
import numpy as np
import pymap3d
import pynmea2
import pytest

from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import pipeline
from urbanvla_jax.route import geo
from urbanvla_jax.serving import actuators, recording, safety
from urbanvla_jax.serving.recording import Decision, Recorder
from urbanvla_jax.serving.sensors import NmeaGnss, Reading
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.text.tokenizer import Tokenizer

ORIGIN = (48.1372, 11.5756, 520.0)


def _straight(n=8, step=0.5):
    return np.stack([np.arange(1, n + 1) * step, np.zeros(n), np.zeros(n)], 1).astype(np.float32)


def test_a_trajectory_that_must_not_be_executed_is_named():
    good = _straight()
    assert safety.trajectory_problem(good, 8) is None
    nan = good.copy()
    nan[3, 1] = np.nan
    backward = good.copy()
    backward[5, 0] = -2.0
    spun = good.copy()
    spun[2, 2] = 9.0
    far = good.copy()
    far[7, 1] = 150.0
    cases = {"nan": (nan, "trajectory: waypoint 3 is not finite"),
             "shape": (good[:, :2], "trajectory: expected (8, 3) floats, got (8, 2)"),
             "count": (good[:6], "trajectory: expected (8, 3) floats, got (6, 3)"),
             "ints": (good.astype(np.int32), "trajectory: expected (8, 3) floats"),
             "backward": (backward, "trajectory: waypoint 5 [-2.0, 0.0, 0.0] lies behind the robot"),
             "yaw": (spun, "trajectory: waypoint 2 [1.5, 0.0, 9.0] has |yaw| > 3.1416 rad"),
             "far": (far, "trajectory: waypoint 7 [4.0, 150.0, 0.0] lies beyond 20.0 m")}
    for name, (trajectory, reason) in cases.items():
        assert safety.trajectory_problem(trajectory, 8).startswith(reason), name
    slightly_back = good.copy()
    slightly_back[0, 0] = -0.3                          # within max_backward_m = 0.5
    assert safety.trajectory_problem(slightly_back, 8) is None


def test_clip_trajectory_follows_the_controllers_arc():
    # Waypoint 1 at (2, 1): the controller's arc has curvature 2 y / d^2 = 0.4 and reaches it after
    # atan2(0.8, 0.6) / 0.4 = 2.318 m; cut at 1.5 m it ends at theta = 0.6 on that arc, facing along
    # it. Where the robot is to be later is not the next decision's motion, and stays.
    trajectory = np.array([[2.0, 1.0, 0.9], [4.0, 6.0, 1.0], [5.0, 8.0, 1.2]])
    cut = safety.clip_trajectory(trajectory, 1.5)
    np.testing.assert_allclose(cut[0], [np.sin(0.6) / 0.4, (1 - np.cos(0.6)) / 0.4, 0.6], atol=1e-6)
    np.testing.assert_allclose(cut[1:], trajectory[1:], atol=1e-6)
    # The simulator's controller drives the same motion for both.
    drive = lambda t: np.asarray(env_lib.track_motion(jnp.asarray(t, jnp.float32), 1.5, 5))[-1]  # noqa: E731
    np.testing.assert_allclose(drive(cut), drive(trajectory), atol=1e-5)
    short = np.array([[0.5, 0.0, 0.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(safety.clip_trajectory(short, 1.5), short)
    spin = np.array([[0.0, 0.01, 1.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(safety.clip_trajectory(spin, 1.5), spin)


def test_a_stall_skips_the_missed_ticks_instead_of_bursting():
    assert safety.next_tick(10.0, 10.1, 0.5) == (10.5, 0)          # on time
    assert safety.next_tick(10.0, 10.5, 0.5) == (10.5, 0)          # exactly at the next tick
    assert safety.next_tick(10.0, 11.7, 0.5) == (12.0, 3)          # 10.5, 11.0, 11.5 missed
    assert safety.next_tick(10.0, 12.0, 0.5) == (12.0, 3)


class _Log:
    def __init__(self):
        self.events, self.lock = [], threading.Lock()

    def command(self, trajectory, valid_for_s):
        with self.lock:
            self.events.append(("command", time.monotonic(), valid_for_s))

    def stop(self, reason):
        with self.lock:
            self.events.append(("stop", time.monotonic(), reason))


def test_a_command_expires_by_itself_when_no_new_one_comes():
    inner = _Log()
    actuator = actuators.Supervised(inner)
    try:
        for _ in range(3):                                  # commands faster than they expire: no stop
            actuator.command(_straight(), 0.3)
            time.sleep(0.1)
        assert [e[0] for e in inner.events] == ["command"] * 3
        sent = inner.events[-1][1]
        deadline = time.monotonic() + 2.0
        while len(inner.events) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        kind, at, reason = inner.events[-1]
        assert kind == "stop" and reason == "command expired: no new command within 0.30 s"
        assert 0.3 <= at - sent < 0.3 + 0.25 and actuator.watchdog.expired == 1
        actuator.stop("operator")                           # a stop disarms: nothing expires later
        actuator.command(_straight(), 0.2)
        actuator.stop("done")
        time.sleep(0.4)
        assert [e[2] for e in inner.events if e[0] == "stop"] == [
            "command expired: no new command within 0.30 s", "operator", "done"]
        assert actuator.watchdog.expired == 1
    finally:
        actuator.close()


def test_actuators_come_from_entry_points_and_nothing_else(install_actuator):
    install_actuator("my_base", "class Base:\n"
                                "    def __init__(self, port='none'):\n        self.port = port\n"
                                "    def command(self, trajectory, valid_for_s):\n        pass\n"
                                "    def stop(self, reason):\n        pass\n")
    assert {"logging", "my_base"} <= set(actuators.available())
    base = actuators.load("my_base", actuators.parse_options(["port=/dev/ttyACM0"]))
    assert type(base).__name__ == "Base" and base.port == "/dev/ttyACM0"
    assert isinstance(actuators.load("logging"), actuators.LoggingActuator)
    for name in ("os:system", "my_base:Base", "subprocess"):        # module paths are never imported
        with pytest.raises(ValueError, match="unknown actuator"):
            actuators.load(name)
    with pytest.raises(ValueError, match="KEY=VALUE"):
        actuators.parse_options(["port"])


def _nmea(path, fixes, headings=()):
    """GGA + RMC per (seconds, north metres, speed m/s, course deg); HDT (seconds, deg) after them."""
    lines = []
    for t, north, speed, course in fixes:
        stamp = datetime.time(12, 0, int(t)).strftime("%H%M%S.00")
        lat, lon, _ = pymap3d.enu2geodetic(0.0, north, 0.0, *ORIGIN)
        lat_s, lon_s = f"{int(lat):02d}{(lat % 1) * 60:07.4f}", f"{int(lon):03d}{(lon % 1) * 60:07.4f}"
        lines.append(str(pynmea2.GGA("GP", "GGA", (stamp, lat_s, "N", lon_s, "E", "1", "08", "0.9", "520.0", "M",
                                                    "47.0", "M", "", ""))))
        lines.append(str(pynmea2.RMC("GP", "RMC", (stamp, "A", lat_s, "N", lon_s, "E", f"{speed / 0.514444:.2f}",
                                                    f"{course:.1f}", "211226", "", ""))))
        lines += [str(pynmea2.HDT("GP", "HDT", (f"{h:.1f}", "T"))) for s, h in headings if s == t]
    path.write_text("\n".join(lines) + "\n")


def test_an_unknown_heading_is_nan_until_motion_a_compass_or_the_user_gives_one(tmp_path):
    origin = geo.Origin(*ORIGIN)
    standing = [(t, 0.0, 0.0, 271.0) for t in range(4)]          # standing, course 271 deg: says nothing
    _nmea(tmp_path / "standing.nmea", standing)
    gnss = NmeaGnss(str(tmp_path / "standing.nmea"), origin, lambda: 0.0, replay=True)
    pose, _, _ = gnss.latest(2.0)
    assert np.isnan(pose[2]) and np.allclose(pose[:2], 0.0, atol=0.05)
    flagged = NmeaGnss(str(tmp_path / "standing.nmea"), origin, lambda: 0.0, replay=True, initial_heading_deg=90.0)
    assert flagged.latest(2.0)[0][2] == pytest.approx(0.0)                      # 90 deg CW from north: east
    _nmea(tmp_path / "compass.nmea", standing, headings=[(2, 180.0)])
    compass = NmeaGnss(str(tmp_path / "compass.nmea"), origin, lambda: 0.0, replay=True)
    assert np.isnan(compass.latest(1.0)[0][2]) and compass.latest(2.0)[0][2] == pytest.approx(-math.pi / 2)
    walking = standing[:2] + [(2, 1.2, 1.2, 0.0), (3, 2.4, 1.2, 0.0)]           # then due north at 1.2 m/s
    _nmea(tmp_path / "walking.nmea", walking)
    moving = NmeaGnss(str(tmp_path / "walking.nmea"), origin, lambda: 0.0, replay=True)
    assert np.isnan(moving.latest(1.0)[0][2]) and moving.latest(3.0)[0][2] == pytest.approx(math.pi / 2)
    assert geo.parse_sentence("$GPHDT,274.07,T*03") == (None, pytest.approx(274.07))
    assert geo.parse_sentence("$GPHDT,274.07,T*00") == (None, None) == geo.parse_sentence("$GPHDT,,T*1B")


def _info(num_cameras=2, h=6, w=10):
    return recording.dataset_info(image_shapes=[(h, w)] * num_cameras, azimuths=[0.0, math.pi][:num_cameras],
                                  hfov_deg=[120.0, 100.0][:num_cameras], period_s=0.5, num_waypoints=8)


def _step_reading(t, north):
    images = np.full((2, 6, 10, 3), 10 * t, np.uint8)
    capture = 100.0 + 0.5 * t + 0.01 * (t % 2)                 # 10 ms late on odd decisions
    return Reading(images, np.array([capture, capture + 0.002]), np.array([0.0, north, math.pi / 2]), capture,
                   np.array([[0.0, 0.0], [0.0, 20.0]]))


def _decision(t, stop=None):
    return Decision(t, 100.0 + 0.5 * t, None if stop else _straight(), stop, round_trip_ms=None if stop else 40.0 + t)


def test_a_killed_recording_keeps_every_step_written_before_the_kill(tmp_path):
    writer = E.DatasetWriter(str(tmp_path / "drive"), _info())
    routes = {E.route_id(0, "reference"): [[0.0, 0.0], [0.0, 20.0]], E.route_id(0, "nav"): [[0.0, 0.0], [0.0, 20.0]]}
    stream = writer.stream(0, routes, {"seed": 7})
    for t in range(3):
        stream.append(E.StepRecord(images=np.zeros((2, 6, 10, 3), np.uint8), pose=np.array([0.0, t, 0.0]),
                                   reference_route_id=E.route_id(0, "reference"), nav_route_id=E.route_id(0, "nav"),
                                   action=_straight(), expert_trajectory=_straight(), time_s=0.5 * t),
                      {"stop": None, "t": t})
    with open(stream.folder + "/" + stream.EXTRAS, "a") as f:
        f.write('{"stop": nu')                              # the kill cut a line of step 3 halfway
    assert writer.committed_episodes() == []                # not part of the dataset yet
    with pytest.raises(ValueError, match="already in"):
        writer.stream(0, routes)
    # The kill also left a step half-written (its temporary file), and a stream of episode 1 that
    # never wrote its routes, and a folder of an episode committed just before the kill.
    (tmp_path / "drive" / "shards" / ".partial-episode_000000" / ".tmp-x1y2step_000003.record").write_bytes(b"\0")
    (tmp_path / "drive" / "shards" / ".partial-episode_000001").mkdir()
    assert E.DatasetWriter(str(tmp_path / "drive"), _info()).recover_partial() == [0]
    other = E.DatasetWriter(str(tmp_path / "drive"), _info())
    (tmp_path / "drive" / "shards" / ".partial-episode_000000").mkdir()
    (tmp_path / "drive" / "shards" / ".partial-episode_000000" / "meta.json").write_text('{"routes": {}, "meta": {}}')
    assert other.recover_partial() == [] and sorted(p.name for p in (tmp_path / "drive" / "shards").iterdir()) == [
        "episode_000000.array_record", "episode_000000.json"]
    writer.finalize()
    dataset = E.open_dataset(str(tmp_path / "drive"))
    E.validate(str(tmp_path / "drive"))
    meta = dataset.episodes[0]["meta"]
    assert dataset.episode_length(0) == 3 and meta["truncated"] and meta["recovered"] and meta["seed"] == 7
    assert [s["t"] for s in meta[E.STEP_EXTRAS]] == [0, 1, 2]
    assert [float(s.pose[1]) for s in dataset.iter_episode(0)] == [0.0, 1.0, 2.0]


def test_a_recorded_drive_labels_its_end_its_stops_and_native_cameras(tmp_path):
    root = str(tmp_path / "drive")
    recorder = Recorder(root, _info())
    assert recorder.begin(np.array([[0.0, 0.0], [0.0, 20.0]]), {"seed": 3}) == 0
    for t in range(4):
        recorder.add(_step_reading(t, 2.0 * t), _decision(t, stop="gnss: no fix" if t == 2 else None))
    recorder.end(terminal=False, reason="max_decisions")            # cut short: truncated, no done
    assert recorder.begin(np.array([[0.0, 0.0], [0.0, 20.0]])) == 1
    for t in range(2):
        recorder.add(_step_reading(t, 10.0 * (t + 1)), _decision(t))
    recorder.end(terminal=True, reason="finished")
    recorder.close()
    dataset = E.open_dataset(root)
    E.validate(root)
    cut, ended = dataset.episodes[0]["meta"], dataset.episodes[1]["meta"]
    steps = list(dataset.iter_episode(0))
    assert cut["truncated"] and cut["end"] == "max_decisions" and not any(s.done for s in steps)
    assert ended["truncated"] is False and [s.done for s in dataset.iter_episode(1)] == [False, True]
    assert [s["stop"] for s in cut[E.STEP_EXTRAS]] == [None, None, "gnss: no fix", None]
    assert [s["round_trip_ms"] for s in cut[E.STEP_EXTRAS]] == [40.0, 41.0, None, 43.0]
    # Frames at their capture times (0.01 s late on odd decisions), relative to the first.
    assert [s.time_s for s in steps] == pytest.approx([0.0, 0.51, 1.0, 1.51])
    np.testing.assert_array_equal(steps[2].action, np.zeros((8, 3)))       # a stop executes nothing
    # Completion: progress along the 20 m route, 2 m a decision (the last step gains nothing).
    assert [s.reward_terms.completion for s in steps] == pytest.approx([0.1, 0.1, 0.1, 0.0])
    assert [(c.height, c.width, c.hfov_deg) for c in dataset.info.cameras] == [(6, 10, 120.0), (6, 10, 100.0)]
    assert steps[1].images.shape == (2, 6, 10, 3) and int(steps[1].images[0, 0, 0, 0]) == 10
    with pytest.raises(ValueError, match="cameras"):
        Recorder(root, _info(h=12))                                     # another rig into the same folder


def test_a_failed_write_is_raised_by_the_recorder_s_next_call(tmp_path, monkeypatch):
    recorder = Recorder(str(tmp_path / "drive"), _info())
    recorder.begin(np.array([[0.0, 0.0], [0.0, 20.0]]))

    def full(self, step, extras=None):
        raise OSError(28, "No space left on device")
    monkeypatch.setattr(E.EpisodeStream, "append", full)
    recorder.add(_step_reading(0, 0.0), _decision(0))
    recorder.add(_step_reading(1, 2.0), _decision(1))          # writes decision 0: fails in the writer
    with pytest.raises(RuntimeError, match="writing failed: .*No space left on device"):
        recorder.end(terminal=False, reason="max_decisions")


def test_the_recorder_drops_what_it_cannot_write_in_time_and_skips_unposed_decisions(tmp_path, monkeypatch):
    slow_append = E.EpisodeStream.append

    def slow(self, step, extras=None):
        time.sleep(0.2)
        slow_append(self, step, extras)
    monkeypatch.setattr(E.EpisodeStream, "append", slow)
    recorder = Recorder(str(tmp_path / "drive"), _info(), max_queued=1)
    recorder.begin(np.array([[0.0, 0.0], [0.0, 20.0]]))
    started = time.perf_counter()
    for t in range(6):
        recorder.add(_step_reading(t, 2.0 * t), _decision(t))
    unposed = _step_reading(6, 12.0)
    unposed.gnss_pose = np.array([0.0, 12.0, np.nan])               # the heading is unknown
    recorder.add(unposed, _decision(6))
    assert time.perf_counter() - started < 0.3                       # the loop never waited for the disk
    recorder.end(terminal=False, reason="max_decisions")
    recorder.close()
    dataset = E.open_dataset(str(tmp_path / "drive"))
    meta = dataset.episodes[0]["meta"]
    assert meta["unrecorded_steps"] == 1 and meta["dropped_steps"] >= 1
    assert dataset.episode_length(0) + meta["dropped_steps"] == 6
    assert [s["decision"] for s in meta[E.STEP_EXTRAS]] == sorted(s["decision"] for s in meta[E.STEP_EXTRAS])


def test_a_failing_stop_does_not_kill_the_watchdog_and_a_dead_one_refuses_commands():
    class Flaky(_Log):
        def stop(self, reason):
            super().stop(reason)
            if reason.startswith("command expired") and len(self.events) < 3:
                raise OSError("serial port hiccup")

    inner = Flaky()
    actuator = actuators.Supervised(inner)
    for _ in range(2):                                     # two expiries: the first stop raised
        actuator.command(_straight(), 0.05)
        time.sleep(0.3)
    assert actuator.watchdog.expired == 2 and [e[0] for e in inner.events] == ["command", "stop"] * 2
    actuator.watchdog.close()                              # a watchdog that is gone: no command without it
    with pytest.raises(RuntimeError, match="watchdog is not running"):
        actuator.command(_straight(), 0.5)
    assert inner.events[-1][0] == "stop"


@pytest.mark.parametrize("mode", ["sft", "iql"])
def test_training_skips_the_steps_of_a_drive_that_have_no_label(tmp_path, mode, input_spec):
    root = str(tmp_path / "drive")
    recorder = Recorder(root, _info())
    recorder.begin(np.array([[0.0, 0.0], [0.0, 20.0]]))
    kinds = ["drive", "stop", "takeover", "drive", "drive"]
    for t, kind in enumerate(kinds):
        decision = _decision(t, stop="gnss: no fix" if kind == "stop" else None)
        if kind == "takeover":
            decision = Decision(t, 100.0 + 0.5 * t, None, None, takeover=True)
        recorder.add(_step_reading(t, 2.0 * t), decision)
    recorder.end(terminal=True, reason="finished")
    recorder.close()
    config = pipeline.PipelineConfig(inputs=input_spec(num_frames=2, azimuths=(0.0, math.pi), num_cameras=2),
                                     datasets=((root, 1.0),), mode=mode, batch_size=1, htl_probability=0.0)
    sampler = pipeline.NavigationSampler(E.open_dataset(root), config, Tokenizer.default())
    kept = [t for t in range(len(kinds)) if sampler.sample(t, np.random.default_rng(0)) is not None]
    # SFT imitates only what the policy drove; IQL keeps the stop (a real transition: standing still).
    assert kept == ([0, 3, 4] if mode == "sft" else [0, 1, 3, 4])
