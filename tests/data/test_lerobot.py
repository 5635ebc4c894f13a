"""LeRobotDataset v3.0 export and import (``data.lerobot``, ``urbanvla-dataset``) on the hand-made
dataset of conftest: the files read back with pyarrow and PyAV, export -> import gives back the
steps, a foreign dataset imports through a mapping; and (slow, where lerobot is installed)
LeRobot's own ``LeRobotDataset`` reads an export and writes a dataset that imports."""
import importlib
import json
import math
import shutil

import numpy as np
import pytest

from urbanvla_jax import dataset as dataset_cli
from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import lerobot as L
from urbanvla_jax.data import pipeline as P
from urbanvla_jax.policy.transforms import InputSpec
from urbanvla_jax.text.tokenizer import Tokenizer

pq = pytest.importorskip("pyarrow.parquet")
av = pytest.importorskip("av")

FRONT, LEFT = L.IMAGE_PREFIX + "front", L.IMAGE_PREFIX + "left"


def _steps(root):
    ds = E.open_dataset(root)
    return ds, [list(ds.iter_episode(ep)) for ep in range(ds.num_episodes)]


def _assert_same_steps(original, imported, *, image_atol=0):
    a, steps_a = _steps(original)
    b, steps_b = _steps(imported)
    assert a.info == b.info
    assert [e["index"] for e in a.episodes] == [e["index"] for e in b.episodes]
    assert [e["meta"] for e in a.episodes] == [e["meta"] for e in b.episodes]
    for episode_a, episode_b in zip(steps_a, steps_b, strict=True):
        for s, t in zip(episode_a, episode_b, strict=True):
            for field in ("pose", "gnss_pose", "action", "expert_trajectory", "scene"):
                x, y = getattr(s, field), getattr(t, field)
                assert (x is None and y is None) or np.array_equal(x, y), field
            assert (s.reference_route_id, s.nav_route_id, s.reward_terms, s.done, s.time_s) == \
                (t.reference_route_id, t.nav_route_id, t.reward_terms, t.done, t.time_s)
            np.testing.assert_array_equal(a.route(s.nav_route_id), b.route(t.nav_route_id))
            np.testing.assert_array_equal(a.route(s.reference_route_id), b.route(t.reference_route_id))
            assert s.images.shape == t.images.shape
            assert np.abs(s.images.astype(int) - t.images.astype(int)).max() <= image_atol


def _sampler(root, **spec):
    """The SFT pipeline's sampler over the dataset at ``root``."""
    spec = {**dict(num_frames=2, frame_stride=1, decision_dt_s=0.5, image_size=(16, 16), azimuths=(0.0,),
                   num_cameras=2, max_tokens=160, roadbook_horizon_m=40.0, roadbook_step_m=2.0, roadbook_token=True,
                   num_waypoints=4, trajectory_scale=(2.0, 1.0, 0.5)), **spec}
    config = P.PipelineConfig(inputs=InputSpec(**spec), datasets=((str(root), 1.0),), batch_size=2, read_threads=1)
    return P.NavigationSampler(E.open_dataset(str(root)), config, Tokenizer.default())


def _ego(points, pose):
    c, s = math.cos(pose[2]), math.sin(pose[2])
    d = np.asarray(points, float) - pose[:2]
    return np.stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1]], -1)


def _ahead(hand, frame, spacing, n, last=19):
    """The hand episode's true poses ``spacing``, 2 ``spacing``, ... n ``spacing`` frames after
    ``frame`` (held at ``last``), egocentric at ``frame``: (n, 3)."""
    poses = np.stack([hand.true_pose(i) for i in np.minimum(frame + spacing * np.arange(1, n + 1), last)])
    origin = hand.true_pose(frame)
    return np.concatenate([_ego(poses[:, :2], origin), np.angle(np.exp(1j * (poses[:, 2:] - origin[2])))], 1)


@pytest.fixture
def exported(hand, tmp_path):
    """(the hand dataset, its lossless LeRobot export)."""
    root = hand.write(tmp_path / "hand")
    L.export_dataset(root, str(tmp_path / "lerobot"), video_codec="lossless")
    return root, tmp_path / "lerobot"


def test_export_writes_a_lerobot_v3_dataset(exported, hand):
    _, out = exported
    info = json.loads((out / L.INFO).read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 2
    assert (info["total_episodes"], info["total_frames"]) == (2, 40)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    features = info["features"]
    assert features[FRONT]["dtype"] == "video" and features[FRONT]["shape"] == [8, 8, 3]
    assert features[FRONT]["info"]["video.codec"] == "h264" and features[FRONT]["info"]["video.fps"] == 2
    assert features[L.POSE]["names"] == ["x", "y", "yaw"] and features[L.ACTION]["shape"] == [3 * hand.N]
    assert features[L.ROADBOOK]["shape"] == [40] and features[L.NAV_ROUTE]["shape"] == [6]
    assert info[L.INFO_KEY]["dataset"]["cameras"][1]["name"] == "left"

    data = pq.read_table(out / "data/chunk-000/file-000.parquet")
    assert sorted(data.column_names) == sorted(k for k, f in features.items() if f["dtype"] != "video")
    rows = data.to_pylist()
    assert [r["index"] for r in rows] == list(range(40))
    assert [r["frame_index"] for r in rows[:3]] == [0, 1, 2] and rows[20]["episode_index"] == 1
    np.testing.assert_allclose([r["timestamp"] for r in rows[:3]], [0.0, 0.5, 1.0])
    step = 5
    np.testing.assert_array_equal(rows[step][L.POSE], hand.true_pose(step).astype(np.float32))
    np.testing.assert_array_equal(rows[step][L.GNSS_POSE], (hand.true_pose(step) + hand.GNSS_OFFSET).astype(np.float32))
    np.testing.assert_allclose(np.reshape(rows[step][L.ACTION], (hand.N, 3)), hand.future(step), atol=1e-6)
    np.testing.assert_allclose(np.reshape(rows[step][L.EXECUTED], (hand.N, 3)), hand.future(step) + [0.1, 0, 0],
                               atol=1e-6)
    np.testing.assert_array_equal(np.reshape(rows[0][L.NAV_ROUTE], (3, 2)), hand.NAV)
    np.testing.assert_array_equal(np.reshape(rows[0][L.REFERENCE_ROUTE], (3, 2)), hand.REFERENCE)
    # The roadbook at the GNSS pose (0.3, -0.2, 0.05) of step 0 on the nav route (y = 1 up to x = 20):
    # waypoint i at arc 0.3 + 2 (i + 1).
    gnss = hand.true_pose(0) + hand.GNSS_OFFSET
    world = [[0.3 + 2.0 * (i + 1), 1.0] for i in range(3)]
    np.testing.assert_allclose(np.reshape(rows[0][L.ROADBOOK], (20, 2))[:3], _ego(world, gnss), atol=1e-5)
    assert [rows[t][L.COLLISION] for t in (3, 4, 5)] == [False, True, False] and rows[6][L.DEVIATION]
    assert rows[19][L.DONE] and not rows[18][L.DONE] and not any(r[L.STOP] or r[L.TAKEOVER] for r in rows)
    # r = 0.5 * completion - collision - deviation (the manifest's reward weights)
    np.testing.assert_allclose(rows[4][L.REWARD], 0.5 * 1.5 / 50 - 1.0, rtol=1e-6)
    assert rows[7][L.TIME] == 3.5

    tasks = pq.read_table(out / L.TASKS)
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    task_of = dict(zip(tasks.column("task_index").to_pylist(), tasks.column("task").to_pylist()))
    assert task_of[rows[0]["task_index"]] == "Turn left in 20 meters."      # the corner 19.7 m ahead
    assert task_of[rows[19]["task_index"]] == "The destination is 22 meters ahead."

    episodes = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    assert [(e["episode_index"], e["length"], e["dataset_from_index"], e["dataset_to_index"]) for e in episodes] == \
        [(0, 20, 0, 20), (1, 20, 20, 40)]
    assert [e[f"videos/{FRONT}/from_timestamp"] for e in episodes] == [0.0, 10.0]
    assert [e[f"videos/{FRONT}/to_timestamp"] for e in episodes] == [10.0, 20.0]
    assert episodes[1]["tasks"][0] == "Turn left in 20 meters." and episodes[1][L.INDEX_COLUMN] == 1
    assert episodes[0][f"stats/{L.POSE}/count"] == [20]

    stats = json.loads((out / L.STATS).read_text())
    np.testing.assert_allclose(stats[L.POSE]["mean"], np.mean([hand.true_pose(t) for t in range(20)], 0), rtol=1e-6)
    assert stats[L.POSE]["count"] == [40] and set(stats[L.POSE]) >= {"min", "max", "std", "q01", "q99"}
    assert np.shape(stats[FRONT]["mean"]) == (3, 1, 1)

    # The front camera's stream holds both episodes' frames back to back; red = 10 * step + 1.
    with av.open(str(out / f"videos/{FRONT}/chunk-000/file-000.mp4")) as container:
        frames = [(f.time, f.to_ndarray(format="rgb24")) for f in container.decode(video=0)]
    assert len(frames) == 40 and frames[21][0] == 10.5
    assert frames[21][1][0, 0].tolist() == [11, 50, 0]


def test_export_then_import_gives_back_the_steps(exported, hand, tmp_path):
    hand_spec, (hand_root, out) = hand, exported
    back = tmp_path / "back"
    L.import_dataset(str(out), str(back))
    _assert_same_steps(hand_root, back)
    assert E.validate(str(back)).ok
    sample = _sampler(back).sample(5, np.random.default_rng(0))
    assert sample["images"].shape == (2, 2, 16, 16, 3) and sample["trajectory"].shape == (4, 3)
    # One step a second: every other frame, labelled with the poses 1, 2, ... s ahead.
    L.import_dataset(str(out), str(tmp_path / "1s"), decision_dt_s=1.0)
    ds = E.open_dataset(str(tmp_path / "1s"))
    assert (ds.info.decision_dt_s, ds.info.num_waypoints, ds.episode_length(1)) == (1.0, 4, 10)
    (step,) = ds.read_steps(1, [3])
    np.testing.assert_allclose(step.expert_trajectory, _ahead(hand_spec, 6, 2, 4), atol=1e-5)
    (collided,) = ds.read_steps(1, [2])                  # frames 4 and 5: the collision at 4, two gains
    assert collided.reward_terms.collision and not step.reward_terms.collision and step.reward_terms.deviation
    np.testing.assert_allclose(collided.reward_terms.completion, 2 * 1.5 / 50)
    assert ds.read_steps(1, [9])[0].done


def test_lossy_video_codecs_keep_the_frames_close(hand, tmp_path):
    hand_root = hand.write(tmp_path / "hand", episodes=1, size=(64, 64))
    for codec in ("av1", "h264"):
        L.export_dataset(hand_root, str(tmp_path / codec), video_codec=codec)
        L.import_dataset(str(tmp_path / codec), str(tmp_path / f"{codec}-back"))
        _assert_same_steps(hand_root, tmp_path / f"{codec}-back", image_atol=16)


def test_a_recordings_stops_and_takeovers(hand, tmp_path):
    """A drive recording's per-step extras: its stops and takeovers are frames' fields, and the
    episode's meta (extras and all) comes back on import, so SFT skips those steps again."""
    info = E.DatasetInfo(source="teleop", split="train", num_waypoints=hand.N, decision_dt_s=0.5,
                         cameras=(E.CameraInfo("front", 0.0, 8, 8, 120.0), E.CameraInfo("rear", math.pi, 8, 8, 120.0)))
    root = tmp_path / "drive"
    writer = E.DatasetWriter(str(root), info)
    route = {E.route_id(0, "reference"): hand.REFERENCE, E.route_id(0, "nav"): hand.REFERENCE}
    stream = writer.stream(0, route, {"model_sha256": "ab12"})
    for t in range(6):
        trajectory = np.zeros((hand.N, 3), np.float32) if t in (2, 4) else hand.future(t).astype(np.float32)
        stream.append(E.StepRecord(images=np.full((2, 8, 8, 3), 10 * t, np.uint8),
                                   pose=hand.true_pose(t).astype(np.float32), action=trajectory,
                                   reference_route_id=E.route_id(0, "reference"), nav_route_id=E.route_id(0, "nav"),
                                   expert_trajectory=trajectory, time_s=0.5 * t + 0.01 * (t % 2)),
                      {"stop": "stale fix" if t == 2 else None, "takeover": t == 4, "round_trip_ms": 40.0})
    stream.commit({"end": "finished", "truncated": True})
    writer.finalize()
    out = tmp_path / "lerobot"
    L.export_dataset(str(root), str(out), video_codec="lossless")
    rows = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pylist()
    assert [r[L.STOP] for r in rows] == [False, False, True, False, False, False]
    assert [r[L.TAKEOVER] for r in rows] == [False, False, False, False, True, False]
    assert all(math.isnan(v) for v in rows[0][L.GNSS_POSE])                   # a step without a fix
    assert rows[3][L.TIME] == 1.51 and rows[3]["timestamp"] == 1.5            # recorded time, frame time
    back = tmp_path / "back"
    L.import_dataset(str(out), str(back))
    _assert_same_steps(str(root), back)
    sampler = _sampler(back)
    assert [sampler.unlabelled(0, t) for t in range(6)] == [False, False, True, False, True, False]


def _foreign(out, tmp_path):
    """The export ``out`` as a LeRobot dataset of another origin: no episode dataset info."""
    foreign = tmp_path / "foreign"
    shutil.copytree(out, foreign)
    info = json.loads((foreign / L.INFO).read_text())
    del info[L.INFO_KEY]
    (foreign / L.INFO).write_text(json.dumps(info))
    return foreign


def test_a_foreign_dataset_imports_through_a_mapping(exported, hand, tmp_path):
    _, out = exported
    foreign = _foreign(out, tmp_path)
    mapping = L.parse_mapping([f"image.front={FRONT},pose={L.POSE}", f"route={L.NAV_ROUTE}[:6]"])
    with pytest.raises(ValueError, match="a mapping is needed: its cameras, pose and route"):
        L.import_dataset(str(foreign), str(tmp_path / "none"))
    back = tmp_path / "back"
    manifest = L.import_dataset(str(foreign), str(back), mapping=mapping, num_waypoints=hand.N)
    assert (manifest["source"], manifest["num_steps"], [c["name"] for c in manifest["cameras"]]) == \
        ("teleop", 40, ["front"])
    assert E.validate(str(back)).ok
    ds = E.open_dataset(str(back))
    assert ds.episodes[1]["meta"]["lerobot"]["episode_index"] == 1
    step = ds.read_steps(1, [5])[0]
    # The label is the recorded poses 1..N decisions ahead; the camera's frames as they went in.
    np.testing.assert_allclose(step.expert_trajectory, hand.future(5), atol=1e-5)
    np.testing.assert_array_equal(step.images[0, 0, 0], [51, 50, 0])
    np.testing.assert_array_equal(ds.route(step.nav_route_id), hand.NAV)
    assert step.gnss_pose is None and step.reward_terms == E.RewardTerms() and step.time_s == 2.5
    # One step every second (two frames): the label's waypoints 1 s apart.
    L.import_dataset(str(foreign), str(tmp_path / "1s"), mapping=mapping, num_waypoints=2, decision_dt_s=1.0)
    ds = E.open_dataset(str(tmp_path / "1s"))
    assert ds.info.decision_dt_s == 1.0 and ds.episode_length(0) == 10
    step = ds.read_steps(0, [3])[0]
    np.testing.assert_allclose(step.expert_trajectory, hand.future(6)[[1, 3]], atol=1e-5)
    np.testing.assert_array_equal(step.images[0, 0, 0], [61, 0, 0])


def test_bad_input_is_refused_naming_it(exported, hand, tmp_path):
    hand_root, out = exported
    foreign = _foreign(out, tmp_path)
    features = json.loads((foreign / L.INFO).read_text())["features"]
    for mapping, message in [
        ({"image.front": FRONT, "pose": "observation.state[:3]", "route": L.NAV_ROUTE},
         "no feature 'observation.state'; expected one of"),
        ({"image.front": FRONT, "pose": f"{L.POSE}[:2]", "route": L.NAV_ROUTE}, "selects 2 values; expected 3"),
        ({"image.front": L.POSE, "pose": L.POSE, "route": L.NAV_ROUTE}, "is not a camera of the dataset"),
        ({"image.top": FRONT, "pose": L.POSE, "route": L.NAV_ROUTE}, "camera 'top' has no known mounting"),
        ({"image.front": FRONT, "route": L.NAV_ROUTE}, r"\['pose'\] missing"),
        ({"pose": L.POSE, "route": L.NAV_ROUTE}, "no camera; expected image.<camera>"),
        ({"image.front": FRONT, "pose": L.POSE, "route": L.NAV_ROUTE, "speed": L.TIME}, "unknown field 'speed'"),
    ]:
        with pytest.raises(ValueError, match=message):
            L.import_dataset(str(foreign), str(tmp_path / "x"), mapping=mapping)
    with pytest.raises(ValueError, match="labels of steps 2 frames apart are made from the poses ahead"):
        L.import_dataset(str(foreign), str(tmp_path / "x"), decision_dt_s=1.0,
                         mapping={"image.front": FRONT, "pose": L.POSE, "route": L.NAV_ROUTE, "trajectory": L.ACTION})
    with pytest.raises(ValueError, match="expected FIELD=FEATURE"):
        L.parse_mapping(["pose"])
    blind = {k: f for k, f in features.items() if f["dtype"] != "video"}
    with pytest.raises(ValueError, match="the dataset has no cameras"):
        L.resolve_mapping({"pose": L.POSE, "route": L.NAV_ROUTE}, blind)
    # Never into a folder that holds something; nothing of it is touched.
    full = tmp_path / "full"
    full.mkdir()
    (full / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match="exists and is not empty"):
        L.export_dataset(hand_root, str(full))
    with pytest.raises(ValueError, match="exists and is not empty"):
        L.import_dataset(str(out), str(full))
    assert [p.name for p in full.iterdir()] == ["keep.txt"]
    slow = hand.write(tmp_path / "slow", episodes=1)
    manifest = json.loads((tmp_path / "slow" / E.MANIFEST).read_text())
    (tmp_path / "slow" / E.MANIFEST).write_text(json.dumps({**manifest, "decision_dt_s": 0.3}))
    with pytest.raises(ValueError, match="whole number of frames per second"):
        L.export_dataset(slow, str(tmp_path / "y"))
    with pytest.raises(ValueError, match="yuv420p needs an even height and width"):
        L.export_dataset(hand.write(tmp_path / "odd", episodes=1, size=(7, 8)), str(tmp_path / "z"), video_codec="h264")
    with pytest.raises(ValueError, match="SVT-AV1 needs at least 64 pixels a side"):
        L.export_dataset(hand.write(tmp_path / "small", episodes=1, size=(16, 16)), str(tmp_path / "z"))
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists() and not (tmp_path / "z").exists()


def test_command_line(exported, tmp_path, capsys, monkeypatch):
    hand_root, _ = exported
    assert dataset_cli.main(["export", hand_root, str(tmp_path / "lr"), "--format", "lerobot",
                             "--video-codec", "lossless"]) == 0
    assert json.loads(capsys.readouterr().out)["frames"] == 40
    assert dataset_cli.main(["import", str(tmp_path / "lr"), str(tmp_path / "back")]) == 0
    assert json.loads(capsys.readouterr().out)["steps"] == 40
    assert dataset_cli.main(["import", str(tmp_path / "lr"), str(tmp_path / "no"), "--map", "pose=nothing"]) == 1
    features = json.loads((tmp_path / "lr" / L.INFO).read_text())["features"]
    assert capsys.readouterr().err.strip() == ("python -m urbanvla_jax.dataset: error: mapping pose: the dataset has "
                                               f"no feature 'nothing'; expected one of {sorted(features)}")
    foreign = _foreign(tmp_path / "lr", tmp_path)
    (tmp_path / "map.json").write_text(json.dumps({"image.front": FRONT, "pose": L.POSE}))
    assert dataset_cli.main(["import", str(foreign), str(tmp_path / "mapped"), "--map-file", str(tmp_path / "map.json"),
                             "--map", f"route={L.NAV_ROUTE}", "--image-size", "4,6", "--source", "web"]) == 0
    assert json.loads(capsys.readouterr().out) == {"out": str(tmp_path / "mapped"), "episodes": 2, "steps": 40,
                                                   "cameras": ["front"], "source": "web"}
    assert E.open_dataset(str(tmp_path / "mapped")).read_steps(0, [0])[0].images.shape == (1, 4, 6, 3)
    monkeypatch.setattr(L, "_MISSING", "pyarrow")
    assert dataset_cli.main(["export", hand_root, str(tmp_path / "none")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["python -m urbanvla_jax.dataset: error: LeRobot datasets need the 'lerobot' extra (pyarrow is not "
                   "installed): pip install 'urbanvla_jax[lerobot]'"]


def _decoders():
    """LeRobot's video decoders that load here: pyav, and torchcodec where FFmpeg's shared
    libraries are installed (torchcodec raises on import without them)."""
    try:
        importlib.import_module("torchcodec.decoders")
    except (ImportError, RuntimeError, OSError):
        return ["pyav"]
    return ["pyav", "torchcodec"]


@pytest.mark.slow
def test_lerobot_reads_an_export(hand, tmp_path):
    """LeRobot's own reader on a lossless export: frames, poses, actions and tasks as they went in,
    with either decoder, also in windows across an episode's start."""
    robot = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    root = hand.write(tmp_path / "hand")
    L.export_dataset(root, str(tmp_path / "lr"), video_codec="lossless")
    original, steps = _steps(root)
    for decoder in _decoders():
        ds = robot.LeRobotDataset(repo_id="local/hand", root=tmp_path / "lr", video_backend=decoder)
        assert (len(ds), ds.num_episodes, ds.fps) == (40, 2, 2)
        assert ds.meta.camera_keys == [FRONT, LEFT]
        for i in (0, 5, 19, 20, 33, 39):
            item, step = ds[i], steps[i // 20][i % 20]
            for c, key in enumerate((FRONT, LEFT)):
                frame = (item[key].numpy() * 255).round().astype(np.uint8).transpose(1, 2, 0)
                np.testing.assert_array_equal(frame, step.images[c])
            np.testing.assert_array_equal(item[L.ACTION].numpy(), step.expert_trajectory.ravel())
            np.testing.assert_array_equal(item[L.EXECUTED].numpy(), step.action.ravel())
            np.testing.assert_array_equal(item[L.POSE].numpy(), step.pose)
            np.testing.assert_array_equal(item[L.GNSS_POSE].numpy(), step.gnss_pose)
            np.testing.assert_array_equal(item[L.NAV_ROUTE].numpy().reshape(-1, 2), original.route(step.nav_route_id))
            assert bool(item[L.DONE]) == step.done and item["episode_index"].item() == i // 20
        assert ds[0]["task"] == "Turn left in 20 meters." and ds[39]["task"] == "The destination is 22 meters ahead."
        window = robot.LeRobotDataset(repo_id="local/hand", root=tmp_path / "lr", video_backend=decoder,
                                      delta_timestamps={FRONT: [-0.5, 0.0], L.ACTION: [0.0, 0.5]})[20]
        assert window[f"{FRONT}_is_pad"].tolist() == [True, False]
        assert window[FRONT].shape == (2, 3, 8, 8) and round(float(window[FRONT][1, 1, 0, 0]) * 255) == 50
        np.testing.assert_array_equal(window[L.ACTION][1].numpy(), steps[1][1].expert_trajectory.ravel())


@pytest.mark.slow
def test_lerobot_reads_an_av1_export_and_writes_a_dataset_that_imports(hand, tmp_path):
    """An export in LeRobot's default codec (AV1) read by its default decoder; a dataset LeRobot
    itself records (a video and an image camera, other feature names) imported through a mapping."""
    robot = pytest.importorskip("lerobot.datasets.lerobot_dataset")
    root = hand.write(tmp_path / "hand", episodes=1, size=(64, 64))
    L.export_dataset(root, str(tmp_path / "av1"))
    _, (steps,) = _steps(root)
    ds = robot.LeRobotDataset(repo_id="local/av1", root=tmp_path / "av1", video_backend=_decoders()[-1])
    for i in (0, 7, 19):
        frame = (ds[i][FRONT].numpy() * 255).transpose(1, 2, 0)
        assert np.abs(frame - steps[i].images[0]).max() <= 16

    features = {"observation.images.cam_high": {"dtype": "video", "shape": (64, 64, 3),
                                                "names": ["height", "width", "channels"]},
                "observation.images.wrist": {"dtype": "image", "shape": (64, 64, 3),
                                             "names": ["height", "width", "channels"]},
                "observation.state": {"dtype": "float32", "shape": (5,), "names": ["x", "y", "yaw", "v", "w"]},
                "observation.route": {"dtype": "float32", "shape": (8,), "names": None},
                "action": {"dtype": "float32", "shape": (2,), "names": ["v", "w"]}}
    recorded = robot.LeRobotDataset.create(repo_id="local/robot", fps=2, root=tmp_path / "robot", features=features)
    route = np.concatenate([hand.NAV, hand.NAV[-1:]]).ravel().astype(np.float32)
    for episode in range(2):
        for t in range(12):
            image = np.full((64, 64, 3), (10 * t, 40 * episode, 90), np.uint8)
            recorded.add_frame({"observation.images.cam_high": image, "observation.route": route,
                                "observation.images.wrist": np.full((64, 64, 3), 200 - t, np.uint8),
                                "observation.state": np.concatenate([hand.true_pose(t), [1.5, 0.0]]).astype(np.float32),
                                "action": np.array([1.5, 0.0], np.float32), "task": "follow the route"})
        recorded.save_episode()
    recorded.finalize()
    mapping = {"image.front": "observation.images.cam_high", "image.rear": "observation.images.wrist",
               "pose": "observation.state[:3]", "route": "observation.route"}
    L.import_dataset(str(tmp_path / "robot"), str(tmp_path / "imported"), mapping=mapping, num_waypoints=hand.N)
    assert E.validate(str(tmp_path / "imported")).ok
    imported = E.open_dataset(str(tmp_path / "imported"))
    assert imported.num_episodes == 2 and imported.episode_length(1) == 12
    step = imported.read_steps(1, [4])[0]
    np.testing.assert_array_equal(step.pose, hand.true_pose(4).astype(np.float32))
    np.testing.assert_array_equal(imported.route(step.nav_route_id), hand.NAV)
    np.testing.assert_allclose(step.expert_trajectory, hand.future(4, steps=12), atol=1e-5)
    assert np.abs(step.images[0].astype(int) - [40, 40, 90]).max() <= 16
    np.testing.assert_array_equal(step.images[1], np.full((64, 64, 3), 196, np.uint8))     # PNG in the parquet
    assert [c["name"] for c in imported.manifest["cameras"]] == ["front", "rear"]
    assert imported.episodes[1]["meta"]["lerobot"]["tasks"] == ["follow the route"]
