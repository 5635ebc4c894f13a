"""Web-video trajectories: egocentric video + per-frame camera poses -> navigation episodes.

Input is the Sekai layout: for each clip a video file and a pose file beside it with the same
stem (``clip.mp4`` + ``clip.csv`` or ``clip.json``). Pose rows give a timestamp in seconds of
video time and either a ground-plane pose (``x, y, yaw``: metres, radians CCW) or a camera
extrinsic (``tx, ty, tz, qx, qy, qz, qw``: camera-to-world, world z up, OpenCV camera axes with
z looking forward), from which the heading is the camera's forward axis on the ground plane.

Ingestion: poses are checked (finite, strictly increasing timestamps), smoothed with a
Savitzky–Golay filter, resampled at the decision rate, filtered for quality by HTL (too short,
self-intersecting or implausibly jumping paths are rejected), and written as episodes with one
front camera: the expert target is the smoothed path over the next decision interval in the
egocentric frame (N poses, the simulator expert's format), the
reference route the smoothed path, the nav route an HTL-lifted route; rewards are zero.

CLI: ``python -m urbanvla_jax.data.web_video --root DIR --out DIR [--skip-bad]``.
"""
from __future__ import annotations

import argparse
import csv
import dataclasses
import glob
import json
import os
import shutil
import tempfile

import cv2
import numpy as np
from scipy.signal import savgol_filter
from scipy.spatial.transform import Rotation

from urbanvla_jax import geometry
from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import video
from urbanvla_jax.file_modes import umask
from urbanvla_jax.route import htl

VIDEO_EXTENSIONS = (".mp4", ".avi", ".mkv", ".webm", ".mov")


@dataclasses.dataclass(frozen=True)
class WebVideoConfig:
    """Ingestion settings.

    decision_dt_s: seconds between episode steps (the policy's 2 Hz).
    savgol_window_s / savgol_order: Savitzky–Golay window (seconds of pose samples) and order.
    max_jump_m: a jump longer than this between consecutive pose rows (a cut, a SLAM glitch)
      rejects the clip.
    image_size: (H, W) the frames are stored at; hfov_deg: the camera's horizontal field of view.
    """
    decision_dt_s: float = 0.5
    num_waypoints: int = 8
    image_size: tuple[int, int] = (64, 64)
    hfov_deg: float = 90.0
    savgol_window_s: float = 2.0
    savgol_order: int = 2
    max_jump_m: float = 3.0
    image_codec: str = "jpeg"
    seed: int = 0


def read_poses(path: str) -> tuple[np.ndarray, np.ndarray]:
    """Pose file (CSV with a header, or a JSON list of objects) -> (t (K,) s, poses (K, 3) [x, y, yaw]).

    DatasetError names the file and the row index of a NaN value or a non-increasing timestamp.
    """
    if not os.path.exists(path):
        raise E.DatasetError(path, None, "pose file is missing")
    if path.endswith(".json"):
        rows = E.load_json(path, "pose file")
        if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
            raise E.DatasetError(path, None, "expected a JSON list of pose objects")
    else:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f))
    if len(rows) < 2:
        raise E.DatasetError(path, None, f"needs at least 2 pose rows, got {len(rows)}")
    keys = set(rows[0])
    if {"timestamp", "x", "y", "yaw"} <= keys:
        columns = ("timestamp", "x", "y", "yaw")
    elif {"timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw"} <= keys:
        columns = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
    else:
        raise E.DatasetError(path, None, f"expected columns timestamp,x,y,yaw or timestamp,tx,ty,tz,qx,qy,qz,qw; "
                             f"got {sorted(keys)}")
    values = np.empty((len(rows), len(columns)), np.float64)
    for i, row in enumerate(rows):
        try:
            values[i] = [float(row[c]) for c in columns]
        except (KeyError, TypeError, ValueError):
            raise E.DatasetError(path, i, f"row lacks a numeric value for one of {columns}") from None
        if not np.isfinite(values[i]).all():
            raise E.DatasetError(path, i, "non-finite pose value (NaN or inf)")
        if i and values[i, 0] <= values[i - 1, 0]:
            raise E.DatasetError(path, i, f"timestamp {values[i, 0]} does not increase "
                                 f"(previous {values[i - 1, 0]})")
    t = values[:, 0]
    if columns[1] == "x":
        return t, values[:, 1:4]
    norms = np.linalg.norm(values[:, 4:8], axis=1)
    if np.any(norms < 1e-9):
        raise E.DatasetError(path, int(np.argmax(norms < 1e-9)),
                             "zero quaternion (qx, qy, qz, qw all 0): no orientation")
    forward = Rotation.from_quat(values[:, 4:8]).apply([0.0, 0.0, 1.0])
    return t, np.stack([values[:, 1], values[:, 2], np.arctan2(forward[:, 1], forward[:, 0])], -1)


def smooth_poses(t: np.ndarray, poses: np.ndarray, config: WebVideoConfig) -> np.ndarray:
    """Savitzky–Golay smoothing of x, y and the unwrapped yaw; (K, 3) in, (K, 3) out."""
    dt = float(np.median(np.diff(t)))
    window = int(round(config.savgol_window_s / dt)) | 1
    window = min(window, len(t) - (1 - len(t) % 2))
    if window <= config.savgol_order:
        return poses.copy()
    track = np.concatenate([poses[:, :2], np.unwrap(poses[:, 2])[:, None]], -1)
    smooth = savgol_filter(track, window, config.savgol_order, axis=0, mode="interp")
    return np.concatenate([smooth[:, :2], geometry.wrap_angle(smooth[:, 2:])], -1)


def interpolate_poses(t: np.ndarray, poses: np.ndarray, query_t: np.ndarray) -> np.ndarray:
    """Poses (K, 3) sampled at times t, linearly interpolated (yaw unwrapped) at query_t (...,),
    held at the ends -> (..., 3)."""
    yaw = np.unwrap(poses[:, 2])
    q = np.asarray(query_t, np.float64)
    return np.stack([np.interp(q, t, poses[:, 0]), np.interp(q, t, poses[:, 1]),
                     geometry.wrap_angle(np.interp(q, t, yaw))], -1)


def future_trajectories(t: np.ndarray, poses: np.ndarray, step_t: np.ndarray, num_waypoints: int,
                        decision_dt_s: float) -> np.ndarray:
    """Timed-trajectory targets: for each step time, the recorded poses N decisions ahead, as N
    egocentric poses at times step_t + (j + 1) * decision_dt_s (held at the track's end). t (K,),
    poses (K, 3) the smoothed track; step_t (S,) -> (S, N, 3)."""
    query = step_t[:, None] + decision_dt_s * np.arange(1, num_waypoints + 1)[None]
    here = interpolate_poses(t, poses, step_t)
    return geometry.world_to_ego_poses(interpolate_poses(t, poses, query), here).astype(np.float32)


def camera_info(config: WebVideoConfig) -> tuple[E.CameraInfo, ...]:
    return (E.CameraInfo("front", 0.0, config.image_size[0], config.image_size[1], config.hfov_deg),)


def ingest_clip(video_path: str, pose_path: str, writer: E.DatasetWriter, index: int,
                config: WebVideoConfig) -> dict:
    """Ingest one clip as episode `index`. Returns the episode's meta; raises DatasetError when the
    clip is unusable (bad poses, unreadable video, rejected by the HTL quality filter)."""
    t, raw = read_poses(pose_path)
    jumps = np.linalg.norm(np.diff(raw[:, :2], axis=0), axis=1)
    if np.any(jumps > config.max_jump_m):
        row = int(np.argmax(jumps > config.max_jump_m)) + 1
        raise E.DatasetError(pose_path, row, f"implausible jump of {jumps[row - 1]:.1f} m from the previous "
                             f"row (max_jump_m {config.max_jump_m})")
    smooth = smooth_poses(t, raw, config)
    src_fps, count = video.video_info(video_path)
    step_t = np.arange(t[0], min(t[-1], (count - 1) / src_fps) + 1e-9, config.decision_dt_s)
    if len(step_t) < 2:
        raise E.DatasetError(video_path, None, f"clip covers {len(step_t)} decision steps, needs >= 2")
    poses = interpolate_poses(t, smooth, step_t)
    rng = np.random.default_rng([config.seed, index])
    lifted = htl.lift(poses[:, :2], rng, source="web")
    if lifted.route is None:
        raise E.DatasetError(pose_path, None, f"rejected by the HTL quality filter: {lifted.reason.value}")
    frame_index = np.clip(np.round(step_t * src_fps).astype(np.int64), 0, count - 1)
    frames = video.read_frames(video_path, frame_index, size=config.image_size)
    targets = future_trajectories(t, smooth, step_t, config.num_waypoints, config.decision_dt_s)
    ref_id, nav_id = E.route_id(index, "reference"), E.route_id(index, "nav")
    steps = [E.StepRecord(images=frames[k][None], pose=poses[k].astype(np.float32), reference_route_id=ref_id,
                          nav_route_id=nav_id, action=targets[k], expert_trajectory=targets[k],
                          done=k == len(poses) - 1, time_s=float(step_t[k] - step_t[0]))
             for k in range(len(poses))]
    meta = {"video": os.path.basename(video_path), "poses": os.path.basename(pose_path),
            "length_m": float(geometry.arc_length(poses[:, :2])[-1])}
    writer.write_episode(index, steps, {ref_id: poses[:, :2], nav_id: lifted.route}, meta)
    return meta


def find_clips(root: str, *, skip_bad: bool = False) -> tuple[list[tuple[str, str]], list[tuple[str, int | None, str]]]:
    """((video, pose file) pairs of a Sekai-layout directory, sorted by name; the problems of the
    videos skipped). A video without a pose file is an error naming it, or skipped with ``skip_bad``."""
    clips, skipped = [], []
    for video_path in sorted(p for p in glob.glob(os.path.join(root, "*")) if p.lower().endswith(VIDEO_EXTENSIONS)):
        stem = os.path.splitext(video_path)[0]
        pose = next((stem + ext for ext in (".csv", ".json") if os.path.exists(stem + ext)), None)
        if pose is None:
            problem = f"no pose file {os.path.basename(stem)}.csv or .json beside it"
            if not skip_bad:
                raise E.DatasetError(video_path, None, problem)
            skipped.append((video_path, None, problem))
            continue
        clips.append((video_path, pose))
    return clips, skipped


def ingest(clips: list[tuple[str, str]], out: str, config: WebVideoConfig = WebVideoConfig(), *,
           split: str = "train", skip_bad: bool = False, overwrite: bool = False
           ) -> tuple[dict, list[tuple[str, int | None, str]]]:
    """Ingest clips into a web-navigation dataset at `out`. Returns (manifest, skipped problems);
    without `skip_bad` the first bad clip raises its DatasetError (every per-clip failure is one,
    naming the file). The dataset is built in a sibling folder and renamed into place when
    complete: an existing non-empty `out` is refused, or with `overwrite` replaced only then."""
    out = os.path.abspath(out)
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)) and not overwrite:
        raise ValueError(f"out: {out} exists and is not empty; use a new --out, or --overwrite to replace it "
                         "(once the new dataset is complete)")
    info = E.DatasetInfo(source="web", split=split, cameras=camera_info(config),
                         decision_dt_s=config.decision_dt_s, num_waypoints=config.num_waypoints,
                         image_codec=config.image_codec, attributes={"config": dataclasses.asdict(config)})
    os.makedirs(os.path.dirname(out), exist_ok=True)
    staging = tempfile.mkdtemp(prefix=f".{os.path.basename(out)}.partial-", dir=os.path.dirname(out))
    try:
        writer = E.DatasetWriter(staging, info)
        skipped, index = [], 0
        for video_path, pose_path in clips:
            try:
                ingest_clip(video_path, pose_path, writer, index, config)
                index += 1
            except (E.DatasetError, ValueError, OSError, cv2.error) as err:
                if not isinstance(err, E.DatasetError):
                    err = E.DatasetError(video_path, None, f"{type(err).__name__}: {err}")
                if not skip_bad:
                    raise err from None
                skipped.append((err.path, err.index, err.problem))
        if index == 0:
            raise ValueError(f"clips: none of the {len(clips)} clips could be ingested: {skipped[:3]}")
        manifest = writer.finalize(expected_episodes=index, statistics_fn=lambda _: {"skipped_clips": len(skipped)})
        os.chmod(staging, 0o777 & ~umask())
        if os.path.isdir(out) and os.listdir(out):
            replaced = f"{out}.replaced-{os.getpid()}"
            os.replace(out, replaced)
            os.replace(staging, out)
            shutil.rmtree(replaced)
        else:
            if os.path.isdir(out):
                os.rmdir(out)
            os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return manifest, skipped


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", required=True, help="directory of video files with pose files beside them")
    parser.add_argument("--out", required=True, help="output dataset directory")
    parser.add_argument("--split", default="train")
    parser.add_argument("--skip-bad", action="store_true", help="drop and count unusable clips")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a non-empty --out once the new dataset is complete")
    args = parser.parse_args(argv)
    clips, missing = find_clips(args.root, skip_bad=args.skip_bad)
    manifest, skipped = ingest(clips, args.out, split=args.split, skip_bad=args.skip_bad, overwrite=args.overwrite)
    skipped = missing + skipped
    for path, index, problem in skipped:
        print(f"skipped {path}{'' if index is None else f'[{index}]'}: {problem}")
    print(json.dumps({"episodes": manifest["num_episodes"], "steps": manifest["num_steps"],
                      "skipped": len(skipped)}))


if __name__ == "__main__":
    main()
