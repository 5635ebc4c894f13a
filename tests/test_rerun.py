"""Drives, evaluations and scenes as Rerun recordings, written by the commands and read back with
Rerun's own reader (``rerun.chunk.RrdReader``)."""
import math
from collections import defaultdict

import cv2
import numpy as np
import pytest

from urbanvla_jax import evaluate, geometry, rerun_log
from urbanvla_jax.data import episodes as E
from urbanvla_jax.evaluation import closed_loop
from urbanvla_jax.policy.transforms import app_turns, turn_rows
from urbanvla_jax.route.roadbook import Turn, make_roadbook
from urbanvla_jax.serving import recording, replay
from urbanvla_jax.serving.recording import Decision, Recorder
from urbanvla_jax.serving.sensors import Reading
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import expert as expert_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import rollout as rollout_lib
from urbanvla_jax.sim import show
from urbanvla_jax.sim import world as world_lib

RrdReader = pytest.importorskip("rerun.chunk", reason="the optional 'rerun' extra").RrdReader

ROUTE = np.array([[0.0, 0.0], [0.0, 12.0], [12.0, 12.0]])         # north, then right (east)
GNSS_ERROR = np.array([0.5, 0.0, 0.0])                           # the fix lies 0.5 m east of the robot
LATE = "no reply in time within the decision (1.00 s from capture)"
# Per decision of the recorded drive: (stop, late, takeover, contact, a GNSS fix).
DRIVE = [(None, False, False, False, True), (None, False, False, False, True), ("gnss: no fix", False, False, False,
         False), (LATE, True, False, False, True), (None, False, True, False, True), (None, False, False, True, True)]


def read(path) -> dict[str, list[dict]]:
    """Per entity path (no leading '/'), its rows sorted by decision: each a dict of its timelines
    and components (``Archetype:field`` -> the logged values)."""
    rows = defaultdict(list)
    for chunk in RrdReader(path).stream().to_chunks():
        batch = chunk.to_record_batch()
        columns = {name: batch.column(name).to_pylist() for name in batch.schema.names
                   if name != "rerun.controls.RowId"}
        for i in range(chunk.num_rows):
            rows[chunk.entity_path.lstrip("/")].append({name: values[i] for name, values in columns.items()})
    for entity in rows.values():
        entity.sort(key=lambda row: row.get(rerun_log.DECISION, -1))
    return rows


def by_decision(rows, component: str) -> dict[int, object]:
    """{decision: the component's value} of the rows that hold it (not the cleared ones)."""
    return {row[rerun_log.DECISION]: row[component] for row in rows if row.get(component) is not None}


def strip(pose, trajectory) -> np.ndarray:
    """The (N + 1, 2) world points a trajectory is drawn as: the pose, then its waypoints."""
    return np.concatenate([np.asarray(pose)[None, :2], geometry.ego_to_world_points(trajectory[:, :2], pose)])


def _pose(t):
    return np.array([0.0, 2.0 * t, math.pi / 2])


@pytest.fixture(scope="module")
def drive(tmp_path_factory):
    """A recorded drive of six decisions with four 8x12 cameras: two executed, a stop without a
    fix, a late reply, the operator's takeover and a contact."""
    root = tmp_path_factory.mktemp("drive") / "drive"
    info = recording.dataset_info(image_shapes=[(8, 12)] * 4, azimuths=[0.0, math.pi / 2, -math.pi / 2, math.pi],
                                  hfov_deg=[90.0] * 4, period_s=0.5, num_waypoints=8)
    recorder = Recorder(str(root), info)
    recorder.begin(ROUTE, {"turns": turn_rows([Turn("right", position_xy=(0.0, 12.0))])})
    trajectory = np.stack([np.arange(1, 9) * 0.5, 0.1 * np.arange(1, 9), np.zeros(8)], 1).astype(np.float32)
    for t, (stop, late, takeover, contact, fix) in enumerate(DRIVE):
        capture = 100.0 + 0.5 * t + 0.01 * (t % 2)
        images = np.stack([np.full((8, 12, 3), 30 * t + 5 * c, np.uint8) for c in range(4)])
        reading = Reading(images, np.full(4, capture), _pose(t) + GNSS_ERROR if fix else None, capture, ROUTE)
        served = stop is None or late
        decision = Decision(t, capture, None if stop or takeover else trajectory, stop,
                            round_trip_ms=(1200.0 if late else 40.0) if served else None, late=late, takeover=takeover)
        recorder.add(reading, decision, true_pose=_pose(t), contact=contact)
    recorder.end(terminal=False, reason="max_decisions")
    recorder.close()
    return root


def test_a_replayed_drive_holds_its_cameras_routes_roadbook_trajectories_and_events(drive, tmp_path):
    out = tmp_path / "out" / "drive.rrd"
    summary = replay.main([str(drive), "--rerun", str(out)])
    assert summary["rerun"] == str(out)
    rows = read(out)
    steps = list(E.open_dataset(str(drive)).iter_episode(0))
    n = len(DRIVE)
    # Every camera once a decision, the recorded frames (JPEG: within its loss), on both timelines.
    for c, name in enumerate(recording.CAMERA_NAMES):
        images = rows[f"cameras/{name}"]
        assert [r["decision"] for r in images] == list(range(n))
        assert [r["time"].total_seconds() for r in images] == pytest.approx([s.time_s for s in steps])
        for t, r in enumerate(images):
            assert r["EncodedImage:media_type"] == ["image/jpeg"]
            frame = cv2.imdecode(np.asarray(r["EncodedImage:blob"][0], np.uint8), cv2.IMREAD_COLOR)
            assert frame.shape == (8, 12, 3) and abs(float(frame.mean()) - (30 * t + 5 * c)) < 3
    for entity in (rerun_log.REFERENCE_ROUTE, rerun_log.NAV_ROUTE):
        np.testing.assert_allclose(np.asarray(rows[entity][0]["LineStrips3D:strips"][0])[:, :2], ROUTE)
    # The executed trajectory of each decision is the recorded action, from the robot's pose; a
    # stop, a late reply and the takeover execute none (cleared).
    executed = by_decision(rows[rerun_log.EXECUTED], "LineStrips3D:strips")
    assert sorted(executed) == [0, 1, 5]
    for t, points in executed.items():
        np.testing.assert_allclose(np.asarray(points[0])[:, :2], strip(_pose(t), steps[t].action), atol=1e-5)
    assert rerun_log.PREDICTED not in rows                      # no --policy: no policy's trajectory
    centres = by_decision(rows[rerun_log.ROBOT], "Boxes3D:centers")
    np.testing.assert_allclose([centres[t][0][:2] for t in range(n)], [_pose(t)[:2] for t in range(n)], atol=1e-6)
    angles = by_decision(rows[rerun_log.ROBOT], "Boxes3D:rotation_axis_angles")
    assert [angles[t][0]["angle"] for t in range(n)] == pytest.approx([math.pi / 2] * n)
    # The roadbook the model read (at the GNSS fix, the app's turn) drawn from the robot's pose;
    # none without a fix.
    roadbook = by_decision(rows[rerun_log.ROADBOOK], "Points3D:positions")
    assert sorted(roadbook) == [0, 1, 3, 4, 5]
    turns = app_turns(np.asarray(turn_rows([Turn("right", position_xy=(0.0, 12.0))])))
    for t, points in roadbook.items():
        ego = make_roadbook(ROUTE, _pose(t) + GNSS_ERROR, turns=turns).waypoints
        assert len(points) == 20
        np.testing.assert_allclose(np.asarray(points)[:, :2], geometry.ego_to_world_points(ego, _pose(t)), atol=1e-4)
    gnss = by_decision(rows[rerun_log.GNSS], "Points3D:positions")
    np.testing.assert_allclose(gnss[0][0][:2], (_pose(0) + GNSS_ERROR)[:2])
    # Events: the recorded stop reasons, the late reply, the takeover, the contact, the end.
    extras = E.open_dataset(str(drive)).episodes[0]["meta"][E.STEP_EXTRAS]
    assert by_decision(rows[rerun_log.STOP], "TextLog:text") == {
        t: [e["stop"]] for t, e in enumerate(extras) if e["stop"]}
    assert by_decision(rows[rerun_log.LATE], "TextLog:text") == {3: ["reply after its decision, discarded "
                                                                     "(1200 ms round trip)"]}
    assert sorted(by_decision(rows[rerun_log.TAKEOVER], "TextLog:text")) == [4]
    assert by_decision(rows[rerun_log.CONTACT], "TextLog:text") == {5: ["contact"]}
    assert by_decision(rows[rerun_log.END], "TextLog:text") == {5: ["max_decisions"]}
    driven = by_decision(rows[rerun_log.DRIVEN_PATH], "LineStrips3D:strips")
    np.testing.assert_allclose(np.asarray(driven[n - 1][0])[:, :2], [_pose(t)[:2] for t in range(n)], atol=1e-6)
    assert RrdReader(out).blueprints()                           # the viewer's layout comes with it


class _Sideways:
    """A policy whose waypoints go forward and as far left as the GNSS fix is north (a tenth)."""

    def reset(self, batch_size):
        del batch_size

    def __call__(self, observation):
        north = float(observation["gnss_pose"][0, 1])
        return (np.stack([0.5 * np.arange(1, 9), np.full(8, 0.1 * north), np.zeros(8)], 1)[None]).astype(np.float32)


def test_a_replayed_drive_through_a_policy_holds_the_policy_s_trajectories(drive, tmp_path, monkeypatch):
    monkeypatch.setattr(replay.registry, "make_policy", lambda spec, **kwargs: _Sideways())
    out = tmp_path / "drive.rrd"
    replay.main([str(drive), "--policy", "checkpoint:sideways", "--rerun", str(out)])
    predicted = by_decision(read(out)[rerun_log.PREDICTED], "LineStrips3D:strips")
    # The decisions the server answered (the late reply too), from the robot's pose.
    assert sorted(predicted) == [0, 1, 3, 4, 5]
    for t, points in predicted.items():
        expected = _Sideways()({"gnss_pose": (_pose(t) + GNSS_ERROR)[None]})[0]
        np.testing.assert_allclose(np.asarray(points[0])[:, :2], strip(_pose(t), expected), atol=1e-5)


def test_an_evaluation_holds_each_episode_decision_by_decision(tmp_path):
    out = tmp_path / "evaluation.rrd"
    result = closed_loop.main(["--policy", "expert", "--split", "c_turn", "--episodes", "2", "--batch", "2",
                               "--image-size", "16", "--rerun", str(out)])
    rows = read(out)
    # The expert again on the same episodes: its trajectories and the poses they were taken at.
    config = env_lib.EnvConfig(split="c_turn", camera=render_lib.CameraConfig(height=16, width=16))
    decisions = []
    rollout_lib.run(config, [0, 1], expert_lib.ExpertPolicy(), on_decision=lambda run, d: decisions.append(d))
    for b, episode in enumerate(result["per_episode"]):
        prefix, steps = rerun_log.episode_prefix(episode["seed"]), episode["steps"]
        seen = [(np.asarray(d.observation.pose)[b], d.action[b]) for d in decisions if d.running[b]]
        for name in render_lib.CameraConfig().names:
            assert [r["decision"] for r in rows[f"{prefix}/cameras/{name}"]] == list(range(steps))
        assert [r["time"].total_seconds() for r in rows[f"{prefix}/cameras/front"]] == pytest.approx(
            [0.5 * t for t in range(steps)])
        predicted = by_decision(rows[f"{prefix}/{rerun_log.PREDICTED}"], "LineStrips3D:strips")
        executed = by_decision(rows[f"{prefix}/{rerun_log.EXECUTED}"], "LineStrips3D:strips")
        assert sorted(predicted) == sorted(executed) == list(range(steps)) and len(seen) == steps
        for t, (pose, action) in enumerate(seen):
            np.testing.assert_allclose(np.asarray(predicted[t][0])[:, :2], strip(pose, action), atol=1e-4)
        # The robot at each decision and where the episode ended, a decision after the last.
        centres = by_decision(rows[f"{prefix}/{rerun_log.ROBOT}"], "Boxes3D:centers")
        assert sorted(centres) == list(range(steps + 1))
        np.testing.assert_allclose([centres[t][0][:2] for t in range(steps)], [p[:2] for p, _ in seen], atol=1e-4)
        assert by_decision(rows[f"{prefix}/{rerun_log.END}"], "TextLog:text") == {
            steps: [f"reached the goal: {episode['rc']:.0%} of the route in {steps} decisions"]}
        assert len(by_decision(rows[f"{prefix}/{rerun_log.ROADBOOK}"], "Points3D:positions")[0]) == 20
        assert rows[f"{prefix}/{rerun_log.MAP}"][0]["Mesh3D:albedo_texture_format"][0]["width"] == rerun_log.MAP_PX
        assert f"{prefix}/{rerun_log.CONTACT}" not in rows and f"{prefix}/{rerun_log.STOP}" not in rows


def test_a_scene_holds_the_task_start(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert show.main(["--split", "c_turn", "--image-px", "16", "--rerun", "scene.rrd"]) == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["scene.rrd"]          # no picture asked for
    rows = read(tmp_path / "scene.rrd")
    _, _, start_pose, _, route = world_lib.make_scenario("c_turn")
    for name in render_lib.CameraConfig().names:
        assert [r["decision"] for r in rows[f"cameras/{name}"]] == [0]
    np.testing.assert_allclose(rows[rerun_log.ROBOT][0]["Boxes3D:centers"][0][:2], start_pose[:2], atol=1e-5)
    np.testing.assert_allclose(np.asarray(rows[rerun_log.REFERENCE_ROUTE][0]["LineStrips3D:strips"][0])[:, :2],
                               route, atol=1e-5)
    roadbook = np.asarray(rows[rerun_log.ROADBOOK][0]["Points3D:positions"])[:, :2]
    np.testing.assert_allclose(roadbook, geometry.ego_to_world_points(make_roadbook(route, start_pose).waypoints,
                                                                      start_pose), atol=1e-4)
    assert rerun_log.MAP in rows and not any(e.startswith("world/trajectory") for e in rows)


def test_without_the_extra_rerun_is_refused_in_one_line_before_anything_runs(monkeypatch, tmp_path, capsys, drive):
    monkeypatch.setattr(rerun_log, "rr", None)
    with pytest.raises(rerun_log.MissingExtraError, match=r"^--rerun needs the 'rerun' extra: pip install -e"):
        replay.main([str(drive), "--rerun", str(tmp_path / "d.rrd")])
    monkeypatch.setattr(env_lib, "make_params", lambda *a: pytest.fail("simulated without the extra"))
    assert evaluate.main(["--policy", "expert", "--episodes", "1", "--rerun", str(tmp_path / "e.rrd")]) == 1
    assert capsys.readouterr().err.strip().splitlines() == [
        "python -m urbanvla_jax.evaluate: error: --rerun needs the 'rerun' extra: pip install -e '.[rerun]'"]
    assert not list(tmp_path.iterdir())


def test_contact_and_end_texts():
    assert rerun_log.contact_text([False, False, False, False]) is None
    assert rerun_log.contact_text([True, False, False, True]) == "object, road"
    assert rerun_log.end_text({"reached_goal": False, "out_of_corridor": True, "route_completion": 0.25,
                               "steps": 7}) == "left the route corridor: 25% of the route in 7 decisions"
