"""Recordings that nothing destroys: one recorder per folder, no writing into what is not a
recording, killed drives recovered with every step that validates, damaged episodes set aside.

A killed drive is a real one: a child process records, waits until its steps are on disk and
kills itself (SIGKILL), leaving its partial episode and its lock behind."""
import importlib.util
import json
import math
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from urbanvla_jax.data import episodes as E
from urbanvla_jax.serving import recording
from urbanvla_jax.serving.recording import Decision, Recorder
from urbanvla_jax.serving.sensors import Reading

ROUTE = np.array([[0.0, 0.0], [0.0, 20.0]])
MODEL = {"policy": "checkpoint:tiny", "step": 2}
# Runs record_until_killed of this file in a child process: argv = this file, folder, decisions, meta.
CHILD = ("import importlib.util, json, sys\n"
         "spec = importlib.util.spec_from_file_location('drive', sys.argv[1])\n"
         "drive = importlib.util.module_from_spec(spec)\n"
         "spec.loader.exec_module(drive)\n"
         "drive.record_until_killed(sys.argv[2], int(sys.argv[3]), json.loads(sys.argv[4]))\n")


def _info(h=6, w=10):
    return recording.dataset_info(image_shapes=[(h, w)] * 2, azimuths=[0.0, math.pi], hfov_deg=[120.0, 100.0],
                                  period_s=0.5, num_waypoints=8)


def _reading(t):
    """Decision t's frames (camera c all 10 t + c), GNSS pose 2 t m north, captured 10 ms late on odd t."""
    images = np.stack([np.full((6, 10, 3), 10 * t + c, np.uint8) for c in range(2)])
    capture = 100.0 + 0.5 * t + 0.01 * (t % 2)
    return Reading(images, np.array([capture, capture]), np.array([0.0, 2.0 * t, math.pi / 2]), capture, ROUTE)


def _time_s(t):
    return 0.5 * t + 0.01 * (t % 2)


def _decision(t):
    trajectory = np.stack([np.arange(1, 9) * 0.5, np.zeros(8), np.zeros(8)], 1).astype(np.float32)
    return Decision(t, 100.0 + 0.5 * t, trajectory, None, round_trip_ms=40.0 + t)


def _drive(recorder, decisions, meta=None):
    index = recorder.begin(ROUTE, meta)
    for t in decisions:
        recorder.add(_reading(t), _decision(t))
    recorder.end(terminal=False, reason="max_decisions")
    return index


def record_until_killed(root, decisions, meta):
    """In a child process: records ``decisions`` decisions of one episode, waits until all but the
    last (written when the next one comes) are on disk, then kills itself."""
    recorder = Recorder(root, _info())
    index = recorder.begin(ROUTE, meta)
    for t in range(decisions):
        recorder.add(_reading(t), _decision(t))
    folder = Path(recorder.writer.partial_path(index))
    deadline = time.monotonic() + 20.0
    while len(list(folder.glob("step_*.record"))) < decisions - 1 and time.monotonic() < deadline:
        time.sleep(0.005)
    os.kill(os.getpid(), signal.SIGKILL)


def _killed_drive(root, decisions, meta):
    """The partial folder a drive of ``decisions`` decisions leaves when its process is killed."""
    done = subprocess.run([sys.executable, "-c", CHILD, __file__, str(root), str(decisions), json.dumps(meta)],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == -signal.SIGKILL, done.stderr
    folder = root / "shards" / ".partial-episode_000000"
    assert len(list(folder.glob("step_*.record"))) == decisions - 1
    return folder


def _tree(root):
    """{relative path: bytes} of every file below ``root``."""
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _pixels(dataset, episode):
    return [int(s.images[0, 0, 0, 0]) for s in dataset.iter_episode(episode)]


def test_a_second_recorder_on_a_live_recording_is_refused_and_the_first_drive_loses_nothing(tmp_path):
    root = tmp_path / "drive"
    first = Recorder(str(root), _info())
    first.begin(ROUTE, {"model": MODEL})
    for t in range(3):
        first.add(_reading(t), _decision(t))
    host = re.escape(socket.gethostname())
    with pytest.raises(ValueError, match=rf"--record: {re.escape(str(root))} is in use by pid {os.getpid()} on host "
                                         rf"{host} since \d{{4}}-\d\d-\d\dT.*wait for it to finish or stop it"):
        Recorder(str(root), _info())
    for t in range(3, 6):
        first.add(_reading(t), _decision(t))
    first.end(terminal=False, reason="max_decisions")
    first.close()
    assert not (root / recording.LOCK).exists()
    dataset = E.open_dataset(str(root))
    assert dataset.num_episodes == 1 and _pixels(dataset, 0) == [0, 10, 20, 30, 40, 50]
    assert [float(s.pose[1]) for s in dataset.iter_episode(0)] == [0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
    # A refused rig releases the lock it took; a later recorder then takes the folder.
    with pytest.raises(ValueError, match="cameras"):
        Recorder(str(root), _info(h=12))
    assert not (root / recording.LOCK).exists()
    later = Recorder(str(root), _info())
    assert json.loads((root / recording.LOCK).read_text())["pid"] == os.getpid()
    later.close()


def test_a_killed_drive_is_recovered_with_its_lock_taken_over_its_begin_meta_and_an_end(tmp_path):
    root = tmp_path / "drive"
    _killed_drive(root, 5, {"seed": 7, "model": MODEL})
    stale = json.loads((root / recording.LOCK).read_text())
    assert stale["pid"] != os.getpid() and stale["host"] == socket.gethostname()
    recorder = Recorder(str(root), _info())
    assert recorder.recovered == [0] and json.loads((root / recording.LOCK).read_text())["pid"] == os.getpid()
    assert _drive(recorder, range(2)) == 1
    recorder.close()
    dataset = E.open_dataset(str(root))
    E.validate(str(root))
    meta = dataset.episodes[0]["meta"]
    assert meta["end"] == E.RECOVERED_END == "recovered: the recording process stopped before the episode ended"
    assert meta["truncated"] is True and meta["recovered"] is True and meta["model"] == MODEL and meta["seed"] == 7
    assert meta["recovery"] == {"dropped_steps": [], "why": {}, "extras_missing": [], "cut_extras_lines": []}
    assert _pixels(dataset, 0) == [0, 10, 20, 30] and not any(s.done for s in dataset.iter_episode(0))
    assert [s["decision"] for s in meta[E.STEP_EXTRAS]] == [0, 1, 2, 3]
    assert dataset.episodes[1]["meta"]["end"] == "max_decisions" and "recovery" not in dataset.episodes[1]["meta"]


@pytest.mark.parametrize("damage", ["removed", "bit flip"])
def test_a_killed_drive_missing_a_step_keeps_every_step_after_it(tmp_path, damage):
    root = tmp_path / "drive"
    folder = _killed_drive(root, 6, {"model": MODEL})              # steps 0..4 on disk
    step = folder / "step_000002.record"
    if damage == "removed":
        step.unlink()
    else:
        blob = bytearray(step.read_bytes())
        blob[len(blob) // 2] ^= 0x01
        step.write_bytes(bytes(blob))
    flipped = None if damage == "removed" else step.read_bytes()
    with pytest.warns(UserWarning, match="episode 0: kept 4 steps, dropped step 2: its record"):
        recorder = Recorder(str(root), _info())
    recorder.close()
    dataset = E.open_dataset(str(root))
    E.validate(str(root))
    meta = dataset.episodes[0]["meta"]
    steps = list(dataset.iter_episode(0))
    assert _pixels(dataset, 0) == [0, 10, 30, 40] and [int(s.images[1, 0, 0, 0]) for s in steps] == [1, 11, 31, 41]
    assert [float(s.pose[1]) for s in steps] == [0.0, 2.0, 6.0, 8.0]
    assert [s.time_s for s in steps] == pytest.approx([_time_s(t) for t in (0, 1, 3, 4)])
    assert [s["decision"] for s in meta[E.STEP_EXTRAS]] == [0, 1, 3, 4]
    assert meta["recovery"]["dropped_steps"] == [2] and meta["model"] == MODEL
    why = meta["recovery"]["why"]["2"]
    if damage == "removed":
        assert why == "its record file is missing" and not (root / E.DAMAGED).exists()
    else:                                   # the damaged record is kept, moved out of the dataset
        assert why == "its record is damaged: checksum mismatch (corrupt record)"
        aside = root / E.DAMAGED / "episode_000000-partial"
        assert (aside / "partial-episode_000000" / "step_000002.record").read_bytes() == flipped
        assert "step 2" in json.loads((aside / E.PROBLEM).read_text())["problem"]
        assert dataset.manifest["damaged"][0]["folder"] == "damaged/episode_000000-partial"


@pytest.mark.parametrize("cut", ["in the middle", "with its newline"])
def test_a_killed_drive_with_an_extras_line_cut_keeps_the_step_without_its_extras(tmp_path, cut):
    root = tmp_path / "drive"
    folder = _killed_drive(root, 6, {})
    lines = (folder / "extras.jsonl").read_text().splitlines(keepends=True)
    assert len(lines) == 5
    lines[2] = lines[2][:len(lines[2]) // 2] + ("\n" if cut == "in the middle" else "")
    (folder / "extras.jsonl").write_text("".join(lines))
    with pytest.warns(UserWarning, match="kept 5 steps, steps .* kept without extras"):
        Recorder(str(root), _info()).close()
    dataset = E.open_dataset(str(root))
    meta = dataset.episodes[0]["meta"]
    lost = [2] if cut == "in the middle" else [2, 3]           # a line merged with the next loses both
    assert _pixels(dataset, 0) == [0, 10, 20, 30, 40]
    assert meta["recovery"]["extras_missing"] == lost and meta["recovery"]["dropped_steps"] == []
    assert meta["recovery"]["cut_extras_lines"] == [3]
    extras = meta[E.STEP_EXTRAS]
    assert [e.get("decision") for e in extras] == [t if t not in lost else None for t in range(5)]
    assert all(set(extras[t]) == {E.MISSING_EXTRAS} for t in lost)


def test_a_bit_flip_in_a_committed_episode_sets_it_aside_and_later_drives_still_commit(tmp_path):
    root = tmp_path / "drive"
    recorder = Recorder(str(root), _info())
    _drive(recorder, range(3))
    _drive(recorder, range(3, 6))
    recorder.close()
    dataset = E.open_dataset(str(root))
    shard = Path(dataset.shard_file(0))
    blob = bytearray(shard.read_bytes())
    blob[len(blob) // 2] ^= 0x01                                      # inside the records' chunk
    shard.write_bytes(bytes(blob))
    with pytest.raises(E.DatasetError, match=re.escape(str(shard))):
        E.validate(str(root))
    side = (root / "shards" / "episode_000000.json").read_bytes()
    recorder = Recorder(str(root), _info())
    assert _drive(recorder, range(6, 9)) == 2
    with pytest.warns(UserWarning, match=r"shards/episode_000000.array_record, shards/episode_000000.json set aside"):
        manifest = recorder.close()
    assert [e["index"] for e in manifest["episodes"]] == [1, 2]
    aside = root / E.DAMAGED / "episode_000000"
    assert (aside / "episode_000000.array_record").read_bytes() == bytes(blob)          # moved whole, not deleted
    assert (aside / "episode_000000.json").read_bytes() == side
    assert manifest["damaged"] == [{"folder": "damaged/episode_000000", **json.loads((aside / E.PROBLEM).read_text())}]
    assert str(shard) in manifest["damaged"][0]["problem"]
    E.validate(str(root))
    dataset = E.open_dataset(str(root))
    assert _pixels(dataset, 0) == [30, 40, 50] and _pixels(dataset, 1) == [60, 70, 80]
    recorder = Recorder(str(root), _info())                        # and every drive after it
    assert _drive(recorder, range(2)) == 3
    assert [e["index"] for e in recorder.close()["episodes"]] == [1, 2, 3]


def _hand_dataset(root):
    """A collected (simulator) dataset made by the data tests' helper."""
    spec = importlib.util.spec_from_file_location("hand", Path(__file__).parents[1] / "data" / "conftest.py")
    hand = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hand)
    return Path(hand.write_hand_dataset(root, episodes=1, steps=3))


@pytest.fixture
def read_only():
    """Makes a folder read-only, for root too (``chattr +i``) where the file system allows; skips
    the test where this user can still write into it."""
    made = []
    immutable = os.geteuid() == 0 and shutil.which("chattr") is not None

    def make(folder: Path) -> None:
        folder.chmod(0o555)
        made.append(folder)
        if immutable:
            subprocess.run(["chattr", "+i", str(folder)], capture_output=True, check=False)
        try:
            (folder / "probe").touch()
        except OSError:
            return
        (folder / "probe").unlink()
        pytest.skip("this user writes into read-only folders here")

    yield make
    for folder in made:
        if immutable:
            subprocess.run(["chattr", "-i", str(folder)], capture_output=True, check=False)
        folder.chmod(0o755)


def test_a_recorder_writes_nothing_into_what_is_not_a_drive_recording(tmp_path, read_only):
    collected = _hand_dataset(tmp_path / "collected")
    before = _tree(collected)
    with pytest.raises(ValueError, match=rf"--record: {re.escape(str(collected))} is not empty and holds no drive "
                                         rf"recording \(no recording.json; found \['manifest.json', 'routes.json', "
                                         r"'shards'\]\); expected a new or empty folder"):
        Recorder(str(collected), _info())
    assert _tree(collected) == before and E.open_dataset(str(collected)).info.source == "sim"
    a_file = tmp_path / "notes.txt"
    a_file.write_text("route notes")
    with pytest.raises(ValueError, match=rf"--record: {re.escape(str(a_file))} is a file; expected a folder"):
        Recorder(str(a_file), _info())
    assert a_file.read_text() == "route notes"
    drive = tmp_path / "drive"
    recorder = Recorder(str(drive), _info())
    _drive(recorder, range(2))
    recorder.close()
    before = _tree(drive)
    read_only(drive)
    with pytest.raises(ValueError, match=rf"--record: {re.escape(str(drive))} cannot be written \(.*\); expected a "
                                         "folder this process may create files in"):
        Recorder(str(drive), _info())
    assert _tree(drive) == before
