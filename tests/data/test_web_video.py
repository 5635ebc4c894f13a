"""Web-video ingestion: a video the test writes + jittered poses of a known L-shaped walk."""
import csv

import cv2
import numpy as np
import pytest

from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import pipeline as P
from urbanvla_jax.data import web_video as W

FPS, SPEED = 10.0, 1.25          # video frame rate; walking speed m/s
LEG1, LEG2 = 30.0, 20.0          # east 30 m, then north 20 m (a left turn)


def true_pose(t):
    """Hand-written ground truth of the walk at times t (s): (K, 3)."""
    s = SPEED * np.asarray(t)
    first = s <= LEG1
    x = np.where(first, s, LEG1)
    y = np.where(first, 0.0, s - LEG1)
    return np.stack([x, y, np.where(first, 0.0, np.pi / 2)], -1)


def frame_colour(i):
    return (10 * (i % 25), 10 * (i // 25), 128)


def write_clip(root, stem, *, jitter=0.15, seed=0, nan_row=None, swap_rows=None):
    n = int((LEG1 + LEG2) / SPEED * FPS)
    writer = cv2.VideoWriter(str(root / f"{stem}.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (64, 48))
    for i in range(n):
        writer.write(np.full((48, 64, 3), frame_colour(i)[::-1], np.uint8))  # BGR
    writer.release()
    t = np.arange(n) / FPS
    poses = true_pose(t)
    rng = np.random.default_rng(seed)
    poses[:, :2] += rng.normal(0, jitter, (n, 2))   # web-video (SLAM/GNSS) noise
    poses[:, 2] += rng.normal(0, 0.05, n)
    rows = [{"timestamp": f"{ti:.3f}", "x": p[0], "y": p[1], "yaw": p[2]} for ti, p in zip(t, poses)]
    if nan_row is not None:
        rows[nan_row]["x"] = "nan"
    if swap_rows is not None:
        rows[swap_rows]["timestamp"], rows[swap_rows + 1]["timestamp"] = (rows[swap_rows + 1]["timestamp"],
                                                                          rows[swap_rows]["timestamp"])
    with open(root / f"{stem}.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["timestamp", "x", "y", "yaw"])
        w.writeheader()
        w.writerows(rows)
    return t, poses


def test_ingest_known_walk(tmp_path, input_spec):
    _, noisy = write_clip(tmp_path, "walk")
    manifest, skipped = W.ingest(W.find_clips(str(tmp_path))[0], str(tmp_path / "ds"))
    assert skipped == [] and manifest["source"] == "web" and manifest["num_episodes"] == 1
    ds = E.open_dataset(str(tmp_path / "ds"))
    steps = list(ds.iter_episode(0))
    duration = (int((LEG1 + LEG2) / SPEED * FPS) - 1) / FPS          # 39.9 s of video
    assert len(steps) == int(duration / 0.5) + 1                      # decision steps every 0.5 s
    # Each step shows the video frame at its time: frame index = 5 * step (0.5 s at 10 fps).
    for k in (0, 7, 40, len(steps) - 1):
        r, g, _ = steps[k].images[0].reshape(-1, 3).mean(0)
        assert int(round(r / 10)) + 25 * int(round(g / 10)) == 5 * k
        assert steps[k].time_s == pytest.approx(0.5 * k)
    # Savitzky-Golay smoothing brings the positions closer to the truth than the raw poses.
    xy = np.stack([s.pose[:2] for s in steps])
    truth = true_pose(0.5 * np.arange(len(steps)))[:, :2]
    raw = noisy[::5, :2][:len(steps)]
    straight = (np.abs(truth[:, 0] - LEG1) > 3) & (truth[:, 0] > 3)  # away from the corner and start
    rms = lambda a: np.sqrt(np.mean(np.sum((a[straight] - truth[straight]) ** 2, -1)))  # noqa: E731
    assert rms(xy) < 0.6 * rms(raw)
    # The target is the timed trajectory of the smoothed path: waypoint j is the pose j + 1 steps
    # (0.5 s each) on, in the egocentric frame, computed here by hand from the steps' poses.
    for k in (10, 45):
        x0, y0, yaw0 = steps[k].pose
        c, s = np.cos(yaw0), np.sin(yaw0)
        target = steps[k].expert_trajectory
        for j in range(8):
            xj, yj, yawj = steps[k + j + 1].pose
            dx, dy = xj - x0, yj - y0
            np.testing.assert_allclose(target[j, :2], [c * dx + s * dy, -s * dx + c * dy], atol=1e-4)
            np.testing.assert_allclose(target[j, 2], np.angle(np.exp(1j * (yawj - yaw0))), atol=1e-4)
        # Walking at about 1.25 m/s: waypoint j about 0.625 (j + 1) m away.
        norms = np.linalg.norm(target[:, :2], axis=1)
        assert abs(norms[0] - 0.625) < 0.15 and np.all(np.diff(norms) > 0)
    assert steps[-1].done and not steps[-2].done
    # The last step is at 39.5 s and the poses end at 39.9 s: every waypoint (40 s on) holds the end.
    last = steps[-1].expert_trajectory
    np.testing.assert_allclose(last, np.repeat(last[:1], 8, 0), atol=1e-6)
    nav = ds.route(E.route_id(0, "nav"))
    assert np.max(np.min(np.linalg.norm(nav[:, None] - xy[None], axis=-1), axis=1)) < 4.5  # HTL corridor 4 m
    assert E.validate(str(tmp_path / "ds")).ok
    # The web dataset feeds the navigation pipeline: one camera of four, resized, HTL routes.
    config = P.PipelineConfig(inputs=input_spec(num_frames=2, image_size=(32, 32)),
                              datasets=((str(tmp_path / "ds"), 1.0),), batch_size=2, htl_probability=1.0,
                              read_threads=1)
    batch = next(iter(P.make_pipeline(config)))
    assert batch["images"].shape == (2, 2, 4, 32, 32, 3) and batch["trajectory"].shape == (2, 8, 3)
    assert batch["camera_mask"].tolist() == [[True, False, False, False]] * 2


def test_bad_pose_files_and_skip_bad(tmp_path):
    write_clip(tmp_path, "a_nan", nan_row=17)
    with pytest.raises(E.DatasetError, match=r"a_nan.csv\[17\]: non-finite pose value"):
        W.read_poses(str(tmp_path / "a_nan.csv"))
    write_clip(tmp_path, "b_order", swap_rows=30)
    with pytest.raises(E.DatasetError, match=r"b_order.csv\[31\]: timestamp 3.0 does not increase"):
        W.read_poses(str(tmp_path / "b_order.csv"))
    write_clip(tmp_path, "c_good")
    (tmp_path / "d_broken.mp4").write_bytes(b"\x00" * 64)
    (tmp_path / "d_broken.csv").write_text((tmp_path / "c_good.csv").read_text())
    with pytest.raises(E.DatasetError, match="a_nan.csv"):
        W.ingest(W.find_clips(str(tmp_path))[0], str(tmp_path / "ds"))
    manifest, skipped = W.ingest(W.find_clips(str(tmp_path))[0], str(tmp_path / "ds"), skip_bad=True)
    assert manifest["num_episodes"] == 1 and manifest["statistics"]["skipped_clips"] == 3
    assert [(p.rsplit("/", 1)[1], i) for p, i, _ in skipped] == [
        ("a_nan.csv", 17), ("b_order.csv", 31), ("d_broken.mp4", None)]
    assert "opencv cannot open" in skipped[2][2]
    (tmp_path / "e_lonely.avi").write_bytes(b"")
    with pytest.raises(E.DatasetError, match="no pose file e_lonely.csv"):
        W.find_clips(str(tmp_path))
    clips, lonely = W.find_clips(str(tmp_path), skip_bad=True)
    assert len(clips) == 4 and [(p.rsplit("/", 1)[1], i) for p, i, _ in lonely] == [("e_lonely.avi", None)]


def test_zero_quaternions_name_the_file_and_row(tmp_path):
    rows = "timestamp,tx,ty,tz,qx,qy,qz,qw\n0.0,0,0,0,0,0,0,1\n0.1,0.1,0,0,0,0,0,0\n"
    (tmp_path / "q.csv").write_text(rows)
    with pytest.raises(E.DatasetError, match=r"q.csv\[1\]: zero quaternion"):
        W.read_poses(str(tmp_path / "q.csv"))


def test_ingesting_into_an_existing_dataset_is_refused_and_a_failed_one_changes_nothing(tmp_path):
    write_clip(tmp_path, "walk")
    clips, _ = W.find_clips(str(tmp_path))
    W.ingest(clips, str(tmp_path / "ds"))
    before = {p: p.read_bytes() for p in (tmp_path / "ds").rglob("*") if p.is_file()}
    with pytest.raises(ValueError, match="ds exists and is not empty; use a new --out, or --overwrite"):
        W.ingest(clips, str(tmp_path / "ds"))
    (tmp_path / "bad.csv").write_text("timestamp,x,y,yaw\n0,0,0,0\n")
    (tmp_path / "bad.avi").write_bytes(b"\x00" * 64)
    with pytest.raises(ValueError, match="none of the 1 clips could be ingested"):
        W.ingest([(str(tmp_path / "bad.avi"), str(tmp_path / "bad.csv"))], str(tmp_path / "ds"),
                 skip_bad=True, overwrite=True)
    assert {p: p.read_bytes() for p in (tmp_path / "ds").rglob("*") if p.is_file()} == before
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".ds")] == []      # no staging left
    manifest, _ = W.ingest(clips, str(tmp_path / "ds"), overwrite=True)
    assert manifest["num_episodes"] == 1 and E.validate(str(tmp_path / "ds")).ok


def test_camera_extrinsics_give_heading(tmp_path):
    # Camera-to-world quaternions, OpenCV axes (z forward), world z up: camera looking along +y.
    from scipy.spatial.transform import Rotation
    look_north = Rotation.from_matrix([[1, 0, 0], [0, 0, 1], [0, -1, 0]])  # columns: cam x, y, z in world
    qx, qy, qz, qw = look_north.as_quat()
    rows = ["timestamp,tx,ty,tz,qx,qy,qz,qw"] + [f"{i * 0.1},{0.0},{i * 0.1},1.5,{qx},{qy},{qz},{qw}" for i in range(3)]
    (tmp_path / "p.csv").write_text("\n".join(rows))
    t, poses = W.read_poses(str(tmp_path / "p.csv"))
    np.testing.assert_allclose(poses[:, 2], np.pi / 2, atol=1e-9)
    np.testing.assert_allclose(poses[:, 1], [0.0, 0.1, 0.2])


@pytest.mark.slow
def test_ingest_simulator_rendered_walk(tmp_path):
    """A walk along a simulator route, rendered by the simulator's front camera, written with opencv
    at 10 fps, poses jittered like web video: the ingested frames are those renders and the
    smoothed path follows the route."""
    import jax

    from urbanvla_jax import geometry
    from urbanvla_jax.sim import render
    from urbanvla_jax.sim import world as world_lib

    world, info = world_lib.generate_world(3, "train")
    _, _, route = world_lib.sample_task(world, info, np.random.default_rng(0))
    path = geometry.resample(route, SPEED / FPS)[:300]                  # 30 s of walking
    yaw = geometry.heading(path)
    camera = render.CameraConfig(height=48, width=64, azimuths=(0.0,), names=("front",))
    draw = jax.jit(lambda p: render.render_cameras(world, p, np.zeros((1, 2)), np.zeros(1, bool), camera)[0])
    frames = [np.asarray(draw(np.array([x, y, a], np.float32))) for (x, y), a in zip(path, yaw)]
    writer = cv2.VideoWriter(str(tmp_path / "sim.avi"), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (64, 48))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    rng = np.random.default_rng(1)
    noisy = path + rng.normal(0, 0.15, path.shape)
    with open(tmp_path / "sim.csv", "w") as f:
        f.write("timestamp,x,y,yaw\n")
        for i, ((x, y), a) in enumerate(zip(noisy, yaw + rng.normal(0, 0.05, len(yaw)))):
            f.write(f"{i / FPS},{x},{y},{a}\n")
    config = W.WebVideoConfig(image_size=(48, 64))
    W.ingest(W.find_clips(str(tmp_path))[0], str(tmp_path / "ds"), config)
    steps = list(E.open_dataset(str(tmp_path / "ds")).iter_episode(0))
    for k in (2, 20, 50):
        # The stored image is the render of frame 5k (0.5 s at 10 fps), not of a neighbour.
        candidates = range(5 * k - 8, 5 * k + 9)
        diff = [np.abs(steps[k].images[0].astype(int) - frames[i].astype(int)).mean() for i in candidates]
        assert list(candidates)[int(np.argmin(diff))] == 5 * k and min(diff) < 12, (k, diff)
    xy = np.stack([s.pose[:2] for s in steps])
    lateral = geometry.project(route, xy).lateral_m
    assert np.sqrt(np.mean(lateral ** 2)) < 0.15
