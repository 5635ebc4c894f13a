"""The robot side's faults, each in the form it was found: a real server, client, ``deploy`` CLI
or recorder, and what the robot must do (stop, refuse naming the cause, lose nothing)."""
import asyncio
import datetime
import math
import os
import signal
import socket
import threading
import time

import numpy as np
import pynmea2
import pytest
from websockets.asyncio.server import serve
from websockets.sync.client import connect as ws_connect

from tests.test_deploy import ANYWHERE, ORIGIN, _gpx, _reading, _Recording, _SimRobots
from urbanvla_jax.data import episodes as E
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.route import geo
from urbanvla_jax.serving import actuators, replay, robot, server, wire
from urbanvla_jax.serving.client import PolicyClient, with_batch_axis
from urbanvla_jax.serving.sensors import NmeaGnss


def _free_port():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def _nmea(path, fixes, *, hdt_until_s=-1.0, timed=True, start=datetime.datetime(2026, 12, 24, 12, 0, 0)):
    """GGA + RMC fixes standing at ORIGIN at each of ``fixes`` seconds from ``start``, an HDT
    sentence (heading 0: north) after each fix up to ``hdt_until_s``; ``timed=False`` leaves the
    UTC time field empty, as a receiver without a time solution does."""
    lat, lon, _ = ORIGIN
    lat_s, lon_s = f"{int(lat):02d}{(lat % 1) * 60:07.4f}", f"{int(lon):03d}{(lon % 1) * 60:07.4f}"
    lines = []
    for s in fixes:
        t = start + datetime.timedelta(seconds=s)
        stamp = t.strftime("%H%M%S.") + f"{t.microsecond // 10000:02d}" if timed else ""
        lines.append(str(pynmea2.GGA("GP", "GGA", (stamp, lat_s, "N", lon_s, "E", "1", "08", "0.9", "520.0", "M",
                                                    "47.0", "M", "", ""))))
        lines.append(str(pynmea2.RMC("GP", "RMC", (stamp, "A", lat_s, "N", lon_s, "E", "0.00", "271.0",
                                                    t.strftime("%d%m%y"), "", ""))))
        if s <= hdt_until_s:
            lines.append(str(pynmea2.HDT("GP", "HDT", ("0.0", "T"))))
    path.write_text("\n".join(lines) + "\n")


# ----------------------------------------------------------------------------- fresh sensors

def test_a_gnss_log_without_utc_times_is_refused_and_a_fix_of_unknown_age_stops_the_robot(served, tmp_path):
    _gpx(tmp_path / "r.gpx", ORIGIN)
    _nmea(tmp_path / "untimed.nmea", [0.5 * i for i in range(20)], timed=False)
    with pytest.raises(ValueError, match=r"gnss: no usable fix in .*untimed.nmea: its 40 fixes carry no UTC time"):
        robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--route", str(tmp_path / "r.gpx"),
                    "--gnss", str(tmp_path / "untimed.nmea"), "--heading", "0", "--max-decisions", "8"])
    driver = robot.Driver(PolicyClient("ws://127.0.0.1:9", timeout_s=0.2), _Recording())
    assert driver.step(_reading(3.0, gnss_stamp=math.nan), 3.0).stop == "gnss: fix of unknown age (no time stamp)"


def test_a_gnss_log_crossing_midnight_plays_on_into_the_next_day(tmp_path):
    _nmea(tmp_path / "midnight.nmea", [0.0, 0.5, 1.0, 1.5], start=datetime.datetime(2026, 12, 24, 23, 59, 59))
    gnss = NmeaGnss(str(tmp_path / "midnight.nmea"), geo.Origin(*ORIGIN), lambda: 100.0, replay=True)
    assert [stamp for stamp, _ in gnss.fixes[::2]] == pytest.approx([100.0, 100.5, 101.0, 101.5])     # GGA, RMC
    assert gnss.latest(101.5)[1] == pytest.approx(101.5)


def test_a_compass_heading_ages_and_an_old_one_stops_the_robot(served, tmp_path, monkeypatch):
    # HDT in the first second only, then fixes standing still every second for 200 s.
    _gpx(tmp_path / "r.gpx", ORIGIN)
    _nmea(tmp_path / "compass.nmea", [float(s) for s in range(200)], hdt_until_s=0.5)
    robots = _SimRobots(monkeypatch)
    robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--route", str(tmp_path / "r.gpx"),
                "--gnss", str(tmp_path / "compass.nmea"), "--max-decisions", "4", "--rate-hz", "0.05",
                "--max-heading-age-s", "5"])
    events = [(kind, why.split(" (")[0]) for _, kind, why in robots.built[0].events]
    assert events == [("command", ""), ("stop", "gnss: heading 20.00 s old"), ("stop", "gnss: heading 40.00 s old"),
                      ("stop", "gnss: heading 60.00 s old"), ("stop", "exit: max_decisions")]
    # A heading given on the command line is as old as the drive's start, the same way.
    _nmea(tmp_path / "standing.nmea", [float(s) for s in range(200)])
    robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--route", str(tmp_path / "r.gpx"),
                "--gnss", str(tmp_path / "standing.nmea"), "--heading", "0", "--max-decisions", "2",
                "--rate-hz", "0.05", "--max-heading-age-s", "5"])
    assert [kind for _, kind, _ in robots.built[1].events] == ["command", "stop", "stop"]


# ----------------------------------------------------------------------------- bounded motion

class _Constant(RuntimePolicy):
    """A policy that answers one trajectory whatever it is shown (a server gone wrong)."""

    def __init__(self, like: RuntimePolicy, trajectory: np.ndarray):
        super().__init__(like.spec, like.tokenizer,
                         lambda inputs: np.repeat(trajectory[None], len(inputs["images"]), axis=0),
                         source={"kind": "constant", "sha256": "c" * 64})


def test_reversing_is_bounded_per_drive(sft_run, monkeypatch):
    tiny = policy_checkpoint.load_policy(sft_run[0])
    back_up = np.tile(np.array([[-0.45, 0.0, 0.0]], np.float32), (tiny.spec.num_waypoints, 1))
    thread = server.PolicyServer(_Constant(tiny, back_up), name="back-up", port=0, max_batch=1).start_in_thread()
    robots = _SimRobots(monkeypatch)
    try:
        records = robot.main(["--server", thread.url, "--robot", "sim", "--seed", "36", "--max-decisions", "12",
                              "--rate-hz", "0.05"])
    finally:
        thread.stop()
    events = robots.built[0].events
    assert [kind for _, kind, _ in events] == ["command"] * 2 + ["stop"] * 11
    assert events[2][2] == ("trajectory: backs up 0.45 m, over what is left of the drive's 1.00 m of reversing "
                            "(--max-reverse-m; 0.90 m used)")
    assert records[0]["driven_length_m"] == pytest.approx(0.90, abs=1e-3)


# ----------------------------------------------------------------------------- calls within the deadline

class _DeafServer:
    """A websocket server that introduces itself with ``metadata`` and then reads nothing more
    (its event loop keeps at most one message queued, so the robot's socket buffers fill)."""

    def __init__(self, metadata: dict):
        self.metadata, self.port = metadata, _free_port()
        self._stop, ready = None, threading.Event()

        async def handler(connection):
            await connection.send(wire.pack(self.metadata))
            await self._stop.wait()

        async def main():
            self._stop = asyncio.Event()
            async with serve(handler, "127.0.0.1", self.port, max_size=None, max_queue=1, compression=None):
                ready.set()
                await self._stop.wait()

        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_until_complete, args=(main(),), daemon=True)
        self.thread.start()
        assert ready.wait(10)

    def close(self):
        self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(10)


def test_a_server_that_stops_reading_cannot_block_the_loop_past_the_decision(served):
    metadata = PolicyClient(served.url).connect()
    deaf = _DeafServer({**metadata, "image_size": [1024, 1024]})            # 12.6 MB a request
    client = PolicyClient(f"ws://127.0.0.1:{deaf.port}", timeout_s=0.5, backoff_s=(0.01, 0.02))
    actuator = _Recording()
    driver = robot.Driver(client, actuator, period_s=0.5)
    longest, decisions = 0.0, []
    try:
        for _ in range(12):
            now = time.monotonic()
            started = time.perf_counter()
            decisions.append(driver.step(_reading(now), now))
            longest = max(longest, time.perf_counter() - started)
    finally:
        client.close()
        deaf.close()
    assert all(d.stop is not None for d in decisions) and all(e[0] == "stop" for e in actuator.events)
    assert any("the server took no request within the deadline (it stopped reading)" in d.stop and d.late
               for d in decisions), [d.stop for d in decisions]
    assert longest < 0.5 + 0.5                  # the decision's budget, and the socket's shutdown (not 28 s)


# ----------------------------------------------------------------------------- what replay is fed

def test_a_server_stall_and_a_reconnect_mid_episode_replay_exactly(sft_run, tmp_path, monkeypatch, capsys):
    port = _free_port()
    threads = [server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), name="checkpoint:tiny", port=port,
                                   max_batch=1).start_in_thread()]

    def fault(t):
        if t == 2:            # the server's event loop stalls for 3 s: two decisions of 2 s go unanswered
            threads[-1]._loop.call_soon_threadsafe(time.sleep, 3.0)
        if t == 6:            # the server restarts: a new connection, an empty camera history
            threads[-1].stop()
            threads.append(server.PolicyServer(policy_checkpoint.load_policy(sft_run[0]), name="checkpoint:tiny",
                                               port=port, max_batch=1).start_in_thread())
        time.sleep(0.05)      # the client's reconnection back-off passes
    _SimRobots(monkeypatch, on_advance=fault)
    try:
        robot.main([*ANYWHERE, "--server", f"ws://127.0.0.1:{port}", "--robot", "sim", "--seed", "37",
                    "--max-decisions", "12", "--rate-hz", "0.5", "--max-step-m", "1000",
                    "--record", str(tmp_path / "drive")])
    finally:
        threads[-1].stop()
    extras = E.open_dataset(str(tmp_path / "drive")).episodes[0]["meta"][E.STEP_EXTRAS]
    assert any(e["late"] for e in extras[2:5])                             # the stall cost a reply
    connections = [e["connection"] for e in extras if e["round_trip_ms"] is not None]
    assert connections[0] == 1 and connections[-1] == 2                      # answered on both connections
    capsys.readouterr()
    summary = replay.main([str(tmp_path / "drive"), "--policy", f"checkpoint:{sft_run[0]}"])
    assert summary["policy"]["compared_decisions"] >= 6
    assert summary["policy"]["max_waypoint_gap_m"] < 1e-4


def test_replay_warns_when_the_per_step_records_are_missing(served, sft_run, tmp_path, capsys):
    robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--seed", "38", "--max-decisions", "3",
                "--rate-hz", "0.05", "--record", str(tmp_path / "drive")])
    side = next(p for p in (tmp_path / "drive" / "shards").iterdir() if p.name.endswith(".json"))
    text = side.read_text()
    side.write_text(text.replace(f'"{E.STEP_EXTRAS}"', '"renamed"'))
    manifest = tmp_path / "drive" / "manifest.json"
    manifest.write_text(manifest.read_text().replace(f'"{E.STEP_EXTRAS}"', '"renamed"'))
    capsys.readouterr()
    summary = replay.main([str(tmp_path / "drive"), "--policy", f"checkpoint:{sft_run[0]}"])
    assert summary["warning"] == (f"3 of 3 steps have no per-step record ({E.STEP_EXTRAS}); they count as not "
                                  "served and are not compared")
    assert summary["warning"] in capsys.readouterr().err


# ----------------------------------------------------------------------------- operator signals

def test_operator_signals_between_drives_do_not_kill_deploy_and_a_takeover_lasts_into_the_next(
        served, monkeypatch, capsys):
    resets = []
    real_reset = robot._reset

    def reset(client):                       # between drives: before each episode starts
        resets.append(None)
        os.kill(os.getpid(), signal.SIGUSR1 if len(resets) == 1 else signal.SIGUSR2)
        real_reset(client)
    monkeypatch.setattr(robot, "_reset", reset)
    robots = _SimRobots(monkeypatch)
    records = robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--seed", "39", "--episodes", "2",
                          "--max-decisions", "2", "--rate-hz", "0.05"])
    assert [r["end"] for r in records] == ["max_decisions", "max_decisions"]
    assert "SIGUSR1 (a contact) came outside a drive: nothing to mark" in capsys.readouterr().err
    assert [kind for _, kind, _ in robots.built[0].events] == ["command", "command", "stop"]
    assert [kind for _, kind, _ in robots.built[1].events] == ["stop"]         # taken over: only the exit stop
    assert signal.getsignal(signal.SIGUSR2) is signal.SIG_DFL


# ----------------------------------------------------------------------------- arguments

@pytest.mark.parametrize("option, value", [("--command-margin-s", "inf"), ("--command-margin-s", "nan"),
                                           ("--max-step-m", "nan"), ("--rate-hz", "nan"), ("--rate-hz", "inf"),
                                           ("--max-reverse-m", "-1"), ("--max-heading-age-s", "0")])
def test_non_finite_or_out_of_range_numbers_are_refused_before_connecting(option, value, capsys):
    with pytest.raises(SystemExit) as exited:
        robot.main(["--server", "ws://127.0.0.1:9", "--robot", "sim", option, value])
    assert exited.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"python -m urbanvla_jax.deploy: error: argument {option}: expected a finite number")


def test_a_command_without_a_finite_expiry_stops_the_actuator_and_never_runs():
    inner = _Recording()
    supervised = actuators.Supervised(inner)
    try:
        for bad in (math.inf, math.nan, -1.0):
            with pytest.raises(ValueError, match="valid_for_s: expected a finite number of seconds >= 0"):
                supervised.command(np.zeros((8, 3), np.float32), bad)
        assert inner.events == [("stop", "a command without a finite expiry")] * 3
        assert supervised.watchdog.alive
    finally:
        supervised.close()


# ----------------------------------------------------------------------------- the server and the local policy

def test_deploy_through_the_server_answers_what_the_local_policy_computes_decision_by_decision(
        served, sft_run, monkeypatch):
    asked = []
    real_infer = PolicyClient.infer

    def infer(self, observation, deadline=None):
        trajectory = real_infer(self, observation, deadline)
        asked.append((observation, trajectory, self.last_history_restarted))
        return trajectory
    monkeypatch.setattr(PolicyClient, "infer", infer)
    records = robot.main([*ANYWHERE, "--server", served.url, "--robot", "sim", "--seed", "10", "--episodes", "2",
                          "--max-decisions", "6", "--rate-hz", "0.05", "--max-step-m", "1000"])
    assert [r["stops"] for r in records] == [0, 0] and len(asked) == 12
    local = policy_checkpoint.load_policy(sft_run[0])                # the server computes at batch 1 too
    for t, (observation, answered, restarted) in enumerate(asked):
        if t % 6 == 0:
            local.reset(1)                                           # each episode starts a new history
        assert not restarted
        np.testing.assert_allclose(local(with_batch_axis(observation))[0], answered, atol=1e-5)


# ----------------------------------------------------------------------------- the server's log

def test_a_robot_that_leaves_mid_request_is_no_error_in_the_servers_log(served, caplog):
    metadata = PolicyClient(served.url).connect()
    observation = {"images": np.zeros((1, metadata["cameras"], *metadata["image_size"], 3), np.uint8),
                   "gnss_pose": np.zeros((1, 3)), "nav_route": np.array([[[0.0, 0.0], [30.0, 0.0]]]),
                   "nav_route_len": np.array([2], np.int32)}
    with caplog.at_level("INFO"):
        for request_id in range(3):
            with ws_connect(served.url, compression=None) as websocket:
                websocket.recv(timeout=10)                         # the metadata
                websocket.send(wire.pack({"type": "infer", "id": request_id, "protocol": wire.PROTOCOL,
                                          "observation": observation}))
            # gone before the reply
        time.sleep(0.5)
        trajectory = PolicyClient(served.url, timeout_s=10).infer({k: v[0] for k, v in observation.items()})
    assert np.isfinite(trajectory).all()
    assert not [r for r in caplog.records if r.levelno >= 40], [r.getMessage() for r in caplog.records]
