"""LeRobotDataset v3.0, both ways: an episode dataset (``data.episodes``: a collection or a drive
recording) written as a LeRobot dataset (``export_dataset``), and a LeRobot dataset with cameras,
a pose and a route read into an episode dataset SFT trains from (``import_dataset``).

Layout written (LeRobot's ``codebase_version`` v3.0, ``fps`` = 1 / ``decision_dt_s``)::

    meta/info.json                           features, fps, totals, file templates; "urbanvla": the
                                             episode dataset's info (cameras, rate, reward weights)
    meta/stats.json                          per feature: min, max, mean, std, count, q01 ... q99
    meta/tasks.parquet                       task text (its pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet one row per episode: length, tasks, where its frames
                                             and videos are, its stats, "urbanvla/meta" (JSON)
    data/chunk-000/file-000.parquet          one row per step (episodes back to back, a new file
                                             past DATA_FILE_MB)
    videos/observation.images.<camera>/chunk-000/file-000.mp4
                                             one stream per camera, episodes back to back
                                             (``videos/<key>/from_timestamp`` in the episodes table),
                                             a new file past VIDEO_FILE_MB

A step's frame holds (world frame: x east, y north; egocentric: x forward, y left; metres, radians):
the cameras (``observation.images.<camera>``), ``observation.pose`` and ``observation.gnss_pose``
(3,) [x, y, yaw] (NaN where a step has no fix), ``observation.route.nav`` and
``observation.route.reference`` (2M,) world polylines [x0, y0, x1, ...] padded to the dataset's
longest route by repeating their last point, ``observation.roadbook`` (2R,) the roadbook's
egocentric waypoints (R = 20, made as the training pipeline makes them: at the GNSS pose where
there is one, on the nav route, corners as turns), ``observation.scene`` (F,) where the simulator
stored its scene features, ``action`` (3N,) the trajectory label (``expert_trajectory``: N timed
egocentric poses [x1, y1, yaw1, ...]), ``executed_trajectory`` (3N,), ``time_s`` the recorded
seconds since the episode start, ``next.done``, ``next.reward`` (λ-weighted with the dataset's
reward weights) and its terms ``next.completion``, ``next.collision``, ``next.deviation``, and
``stop`` / ``takeover`` (a recorded drive's safety stops and operator takeovers; a recovered step
whose extras were lost counts as a stop, as the training pipeline counts it). The task of a frame
is its next-turn instruction ("Turn left in 12 meters.", the ``turn_cue`` instruction form).

The libraries of the ``lerobot`` extra do the formats: pyarrow the parquet files, PyAV (FFmpeg)
the videos: ``av1`` (SVT-AV1, yuv420p, LeRobot's default; frames of at least 64 pixels a side),
``h264`` (x264, yuv420p) or ``lossless`` (x264 RGB, qp 0: the frames decode to the pixels that
went in). Import reads the videos with PyAV too, each camera's file forward, a frame at
``from_timestamp`` + ``timestamp`` (within half a frame period).
"""
from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import re
import shutil
import string
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import cv2
import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.data import episodes as E
from urbanvla_jax.data.web_video import future_trajectories
from urbanvla_jax.file_modes import umask
from urbanvla_jax.policy.transforms import ROADBOOK_HORIZON_M, ROADBOOK_STEP_M
from urbanvla_jax.route.roadbook import instruction_template, make_roadbook, turns_from_corners

try:
    import av
    import pyarrow as pa
    import pyarrow.compute as pc
    import pyarrow.parquet as pq
except ImportError as _error:
    av = pa = pc = pq = None
    _MISSING = _error.name
else:
    _MISSING = None

EXTRA = "lerobot"  # the optional dependencies' extra: pip install 'urbanvla_jax[lerobot]'
CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
INFO = "meta/info.json"
STATS = "meta/stats.json"
TASKS = "meta/tasks.parquet"
EPISODES_DIR = "meta/episodes"
FILE_PATTERN = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + FILE_PATTERN + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + FILE_PATTERN + ".mp4"
EPISODES_PATH = EPISODES_DIR + "/" + FILE_PATTERN + ".parquet"
INFO_KEY = "urbanvla"  # info.json: the episode dataset's DatasetInfo JSON, under "dataset"
INDEX_COLUMN = "urbanvla/index"  # episodes table: the episode's index in the episode dataset
META_COLUMN = "urbanvla/meta"  # episodes table: the episode's meta (JSON text)
INSTRUCTION = "turn_cue"  # the instruction form written as each frame's task
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
READ_STEPS = 64  # steps read at once from an episode dataset (their images are in memory)

IMAGE_PREFIX = "observation.images."
POSE = "observation.pose"
GNSS_POSE = "observation.gnss_pose"
NAV_ROUTE = "observation.route.nav"
REFERENCE_ROUTE = "observation.route.reference"
ROADBOOK = "observation.roadbook"
SCENE = "observation.scene"
ACTION = "action"
EXECUTED = "executed_trajectory"
TIME = "time_s"
DONE = "next.done"
REWARD = "next.reward"
COMPLETION = "next.completion"
COLLISION = "next.collision"
DEVIATION = "next.deviation"
STOP = "stop"
TAKEOVER = "takeover"

# What ``import_dataset`` reads, by the name a mapping gives it, and the feature of an export it
# defaults to; "image.<camera>" names a camera.
FIELDS = {"pose": POSE, "gnss_pose": GNSS_POSE, "route": NAV_ROUTE, "reference_route": REFERENCE_ROUTE,
          "trajectory": ACTION, "executed_trajectory": EXECUTED, "time_s": TIME, "done": DONE,
          "completion": COMPLETION, "collision": COLLISION, "deviation": DEVIATION, "scene": SCENE,
          "stop": STOP, "takeover": TAKEOVER}
REQUIRED_FIELDS = ("pose", "route")
# How many values a field selects (a test and its words); every other field selects one.
_POSE_SIZE = (lambda n: n == 3, "3 values [x, y, yaw]")
_ROUTE_SIZE = (lambda n: n >= 4 and n % 2 == 0, "an even number >= 4 of values [x0, y0, x1, y1, ...]")
_TRAJECTORY_SIZE = (lambda n: n % 3 == 0, "3N values [x1, y1, yaw1, ...]")
_FIELD_SIZES = {"pose": _POSE_SIZE, "gnss_pose": _POSE_SIZE, "route": _ROUTE_SIZE, "reference_route": _ROUTE_SIZE,
                "trajectory": _TRAJECTORY_SIZE, "executed_trajectory": _TRAJECTORY_SIZE,
                "scene": (lambda n: n >= 1, "values")}
_ONE_VALUE = (lambda n: n == 1, "one value")
IMAGE_FIELD = "image."
CAMERA_AZIMUTHS = {"front": 0.0, "left": math.pi / 2, "right": -math.pi / 2, "rear": math.pi}  # radians CCW
_NAME = re.compile(r"[A-Za-z0-9_-]+")
_FORMATTER = string.Formatter()
_SPEC = re.compile(r"(0?\d*d)?")  # the format specs a path template may give its numbers
_SELECTION = re.compile(r"(?P<feature>[^\[\]]+?)(?:\[(?P<start>-?\d*)(?P<colon>:)?(?P<stop>-?\d*)\])?")


@dataclasses.dataclass(frozen=True)
class VideoCodec:
    """An FFmpeg encoder, the pixel format it stores and its options."""
    encoder: str
    pix_fmt: str
    options: Mapping[str, str]


AV1_MIN_SIDE = 64  # pixels: SVT-AV1 builds crash (SIGFPE) on smaller frames, e.g. PyAV 15's at 16 x 16
VIDEO_CODECS = {
    "av1": VideoCodec("libsvtav1", "yuv420p", {"g": "2", "crf": "30", "preset": "12"}),
    "h264": VideoCodec("libx264", "yuv420p", {"g": "2", "crf": "30"}),
    "lossless": VideoCodec("libx264rgb", "rgb24", {"g": "2", "qp": "0"}),
}


class MissingExtraError(ImportError):
    """A library of the ``lerobot`` extra is not installed."""


def require_extra() -> None:
    """``MissingExtraError`` naming the extra when pyarrow or PyAV is not installed."""
    if _MISSING is not None:
        raise MissingExtraError(f"LeRobot datasets need the '{EXTRA}' extra ({_MISSING} is not installed): "
                                f"pip install 'urbanvla_jax[{EXTRA}]'")


# ----------------------------------------------------------------------------- shared

def frames_per_second(decision_dt_s: float) -> int:
    """LeRobot's whole frames per second of a dataset stepping every ``decision_dt_s`` seconds;
    ValueError when 1 / decision_dt_s is not a whole number."""
    fps = 1.0 / decision_dt_s
    if abs(fps - round(fps)) > 1e-6 * fps or round(fps) < 1:
        raise ValueError(f"decision_dt_s: a LeRobot dataset has a whole number of frames per second, "
                         f"1 / {decision_dt_s} s is {fps:g}")
    return int(round(fps))


def _check_out(out: str) -> None:
    if os.path.exists(out) and (not os.path.isdir(out) or os.listdir(out)):
        raise ValueError(f"out: {out} exists and is not empty; expected a new or empty folder")


@contextlib.contextmanager
def _staged(out: str) -> Iterator[str]:
    """A new sibling folder of ``out`` to build it in: renamed to ``out`` once the block completes
    (``_publish``), removed when it raises."""
    parent = os.path.dirname(os.path.abspath(out))
    os.makedirs(parent, exist_ok=True)
    staging = tempfile.mkdtemp(prefix=f".{os.path.basename(os.path.abspath(out))}.partial-", dir=parent)
    try:
        yield staging
        _publish(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise


def _publish(staging: str, out: str) -> None:
    """Renames the complete ``staging`` folder to ``out`` (new or empty; a folder that filled
    meanwhile is not replaced: the rename fails)."""
    os.chmod(staging, 0o777 & ~umask())
    if os.path.isdir(out):
        os.rmdir(out)
    os.replace(staging, out)


def _file_numbers(k: int) -> dict[str, int]:
    """The chunk and file index of a folder's k-th file (CHUNKS_SIZE files a chunk)."""
    return {"chunk_index": k // CHUNKS_SIZE, "file_index": k % CHUNKS_SIZE}


def _stats(values: np.ndarray) -> dict[str, np.ndarray] | None:
    """LeRobot's statistics of (K, D) values over their K rows that are finite: min, max, mean,
    std, q01 ... q99 (D,) and count (1,); None when no row is."""
    values = np.asarray(values, np.float64)
    values = values[np.isfinite(values).all(axis=1)]
    if not len(values):
        return None
    out = {"min": values.min(0), "max": values.max(0), "mean": values.mean(0), "std": values.std(0),
           "count": np.array([len(values)])}
    for q, v in zip(QUANTILES, np.quantile(values, QUANTILES, axis=0)):
        out[f"q{round(q * 100):02d}"] = v
    return out


def _image_stats(frames: Sequence[np.ndarray]) -> dict[str, np.ndarray]:
    """LeRobot's per-channel statistics of sampled (h, w, 3) uint8 frames, in [0, 1], (3, 1, 1);
    count: the frames."""
    stats = _stats(np.concatenate([f.reshape(-1, 3) for f in frames]) / 255.0)
    stats = {k: v.reshape(3, 1, 1) for k, v in stats.items() if k != "count"}
    return {**stats, "count": np.array([len(frames)])}


def _stats_frames(num_frames: int) -> list[int]:
    """The frames of an episode its image statistics sample, as LeRobot samples them: 100
    (all of a shorter episode) to 10,000, growing as num_frames ** 0.75."""
    count = max(min(100, num_frames), min(int(num_frames ** 0.75), 10_000))
    return np.round(np.linspace(0, num_frames - 1, count)).astype(int).tolist()


def _stats_sample(image: np.ndarray) -> np.ndarray:
    """A frame subsampled as LeRobot subsamples it for statistics (to about 150 pixels a side
    from 300 up)."""
    side = max(image.shape[:2])
    return image if side < 300 else image[::side // 150, ::side // 150]


def _aggregate(stats: Sequence[Mapping[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Episodes' statistics of one feature combined as LeRobot combines them: min of mins, max of
    maxes, count-weighted mean and variance (exact), count-weighted quantiles."""
    counts = np.array([float(s["count"][0]) for s in stats])
    total = counts.sum()
    weight = counts.reshape((-1,) + (1,) * np.ndim(stats[0]["mean"])) / total
    means = np.stack([s["mean"] for s in stats])
    mean = (means * weight).sum(0)
    variance = ((np.stack([s["std"] for s in stats]) ** 2 + (means - mean) ** 2) * weight).sum(0)
    out = {"min": np.min([s["min"] for s in stats], 0), "max": np.max([s["max"] for s in stats], 0),
           "mean": mean, "std": np.sqrt(variance), "count": np.array([int(total)])}
    for key in stats[0]:
        if key.startswith("q"):
            out[key] = (np.stack([s[key] for s in stats]) * weight).sum(0)
    return out


def _json_stats(stats: Mapping[str, Mapping[str, np.ndarray]]) -> dict:
    return {key: {k: np.asarray(v).tolist() for k, v in s.items()} for key, s in stats.items()}


# ----------------------------------------------------------------------------- export

def _vector(dtype: str, names: Sequence[str]) -> dict:
    return {"dtype": dtype, "shape": [len(names)], "names": list(names)}


def _scalar(dtype: str) -> dict:
    return {"dtype": dtype, "shape": [1], "names": None}


def _point_names(count: int, first: int = 0) -> list[str]:
    return [f"{axis}{i}" for i in range(first, first + count) for axis in ("x", "y")]


def _pose_names(count: int) -> list[str]:
    return [f"{axis}{i}" for i in range(1, count + 1) for axis in ("x", "y", "yaw")]


def camera_key(name: str) -> str:
    """The LeRobot feature (and video folder) of camera ``name``; ValueError for a name that
    is not letters, digits, ``_`` and ``-``."""
    if not _NAME.fullmatch(name):
        raise ValueError(f"camera name {name!r}: expected letters, digits, '_' and '-' (it names a "
                         "LeRobot feature and its video folder)")
    return IMAGE_PREFIX + name


def _video_codec(name: str, cameras: Sequence[E.CameraInfo]) -> VideoCodec:
    if name not in VIDEO_CODECS:
        raise ValueError(f"video_codec: expected one of {tuple(VIDEO_CODECS)}, got {name!r}")
    codec = VIDEO_CODECS[name]
    try:
        av.codec.Codec(codec.encoder, "w")
    except av.codec.codec.UnknownCodecError:
        raise ValueError(f"video_codec {name}: this PyAV's FFmpeg has no {codec.encoder} encoder; expected one "
                         f"of {tuple(VIDEO_CODECS)} it has") from None
    for camera in cameras:
        if codec.pix_fmt == "yuv420p" and (camera.height % 2 or camera.width % 2):
            raise ValueError(f"video_codec {name}: camera {camera.name} is {camera.height}x{camera.width}; "
                             "yuv420p needs an even height and width (use video_codec lossless)")
        if codec.encoder == "libsvtav1" and min(camera.height, camera.width) < AV1_MIN_SIDE:
            raise ValueError(f"video_codec {name}: camera {camera.name} is {camera.height}x{camera.width}; "
                             f"SVT-AV1 needs at least {AV1_MIN_SIDE} pixels a side (use video_codec h264 or lossless)")
    return codec


class _CameraVideo:
    """One camera's video: its episodes' frames back to back in mp4 files of one stream each,
    a new file at an episode's start once VIDEO_FILE_MB are written to the current one."""

    def __init__(self, root: str, key: str, fps: int, codec: VideoCodec, height: int, width: int):
        self.root, self.key, self.fps, self.codec, self.size = root, key, fps, codec, (height, width)
        self.number, self.container, self.stream = -1, None, None
        self.frames = self.bytes = 0
        self.first_file = None

    def _open(self) -> None:
        self.close()
        self.number += 1
        path = os.path.join(self.root, VIDEO_PATH.format(video_key=self.key, **_file_numbers(self.number)))
        os.makedirs(os.path.dirname(path), exist_ok=True)
        self.first_file = self.first_file or path
        self.container = av.open(path, "w")
        self.stream = self.container.add_stream(self.codec.encoder, rate=self.fps, options=dict(self.codec.options))
        self.stream.height, self.stream.width = self.size
        self.stream.pix_fmt = self.codec.pix_fmt
        self.frames = self.bytes = 0

    def begin_episode(self) -> dict:
        """Where the next episode's frames go: its ``videos/<key>/...`` columns of the episodes
        table, all but ``to_timestamp`` (``end_episode``)."""
        if self.container is None or self.bytes >= VIDEO_FILE_MB * 2 ** 20:
            self._open()
        numbers = _file_numbers(self.number)
        return {f"videos/{self.key}/chunk_index": numbers["chunk_index"],
                f"videos/{self.key}/file_index": numbers["file_index"],
                f"videos/{self.key}/from_timestamp": self.frames / self.fps}

    def add(self, image: np.ndarray) -> None:
        """The next frame: (H, W, 3) uint8 RGB."""
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
        frame.pts = self.frames
        self._mux(self.stream.encode(frame))
        self.frames += 1

    def end_episode(self) -> dict:
        return {f"videos/{self.key}/to_timestamp": self.frames / self.fps}

    def _mux(self, packets) -> None:
        for packet in packets:
            self.bytes += packet.size
            self.container.mux(packet)

    def close(self) -> None:
        if self.container is not None:
            self._mux(self.stream.encode(None))
            self.container.close()
            self.container = None

    def feature(self) -> dict:
        """The LeRobot feature of this camera, its ``info`` read from the first file written."""
        with av.open(self.first_file) as container:
            stream = container.streams.video[0]
            info = {"video.height": stream.height, "video.width": stream.width,
                    "video.codec": stream.codec_context.codec.canonical_name, "video.pix_fmt": stream.pix_fmt,
                    "video.is_depth_map": False, "video.fps": self.fps, "video.channels": 3, "has_audio": False}
        return {"dtype": "video", "shape": [*self.size, 3], "names": ["height", "width", "channels"], "info": info}


def _step_flags(meta: Mapping[str, Any], num_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(stop, takeover) (T,) bool of an episode from its meta's per-step extras (a recorded
    drive's); a step whose extras were lost counts as a stop."""
    stop, takeover = np.zeros(num_steps, bool), np.zeros(num_steps, bool)
    extras = meta.get(E.STEP_EXTRAS)
    if isinstance(extras, list):
        for t, extra in enumerate(extras[:num_steps]):
            if isinstance(extra, dict):
                stop[t] = extra.get("stop") is not None or E.MISSING_EXTRAS in extra
                takeover[t] = bool(extra.get("takeover"))
    return stop, takeover


@dataclasses.dataclass
class _Episode:
    """What an exported episode's rows need, but its route polylines (ids into the dataset's routes)."""
    index: int
    meta: dict
    columns: dict
    nav_ids: list
    reference_ids: list
    scenes: list
    tasks: list
    task_texts: list
    videos: dict
    image_samples: dict


class _Exporter:
    """Writes one episode dataset as a LeRobot dataset into ``root`` (``export_dataset``)."""

    def __init__(self, ds: E.Dataset, root: str, codec: VideoCodec, fps: int):
        self.ds, self.root, self.fps = ds, root, fps
        self.keys = [camera_key(c.name) for c in ds.info.cameras]
        self.videos = [_CameraVideo(root, key, fps, codec, c.height, c.width)
                       for key, c in zip(self.keys, ds.info.cameras)]
        self.template = instruction_template(INSTRUCTION)
        self.turns: dict[str, list] = {}
        self.task_index: dict[str, int] = {}
        self.episodes: list[_Episode] = []

    def _roadbook(self, step: E.StepRecord):
        """The step's roadbook as the training pipeline makes it (GNSS pose where there is one)."""
        rid = step.nav_route_id
        if rid not in self.turns:
            self.turns[rid] = turns_from_corners(self.ds.route(rid))
        pose = step.gnss_pose if step.gnss_pose is not None else step.pose
        return make_roadbook(self.ds.route(rid), pose, horizon_m=ROADBOOK_HORIZON_M, step_m=ROADBOOK_STEP_M,
                             turns=self.turns[rid], template=self.template)

    def add_episode(self, position: int) -> None:
        """Reads episode ``position`` of the dataset (READ_STEPS steps at a time), its frames into
        the videos, the rest kept for the tables."""
        entry = self.ds.episodes[position]
        num_steps = self.ds.episode_length(position)
        videos = {}
        for video in self.videos:
            videos.update(video.begin_episode())
        sampled = set(_stats_frames(num_steps))
        samples = {key: [] for key in self.keys}
        rows, nav_ids, reference_ids, scenes, tasks = [], [], [], [], []
        weights = self.ds.info.reward_weights
        for start in range(0, num_steps, READ_STEPS):
            steps = self.ds.read_steps(position, range(start, min(start + READ_STEPS, num_steps)))
            for t, step in enumerate(steps, start):
                if np.shape(step.images)[1:] != (*self.videos[0].size, 3):
                    raise E.DatasetError(self.ds.shard_file(position), entry["start"] + t,
                                         f"images: expected {(len(self.keys), *self.videos[0].size, 3)} (the "
                                         f"manifest's cameras), got {np.shape(step.images)}")
                for key, video, image in zip(self.keys, self.videos, step.images):
                    video.add(image)
                    if t in sampled:
                        samples[key].append(_stats_sample(image))
                book = self._roadbook(step)
                task = self.task_index.setdefault(book.text, len(self.task_index))
                tasks.append(task)
                terms = step.reward_terms
                rows.append((step.pose, np.full(3, np.nan) if step.gnss_pose is None else step.gnss_pose,
                             book.waypoints.ravel(), np.ravel(step.expert_trajectory), np.ravel(step.action),
                             step.time_s, step.done, terms.completion, terms.collision, terms.deviation,
                             weights["completion"] * terms.completion - weights["collision"] * terms.collision
                             - weights["deviation"] * terms.deviation))
                nav_ids.append(step.nav_route_id)
                reference_ids.append(step.reference_route_id)
                scenes.append(step.scene)
        for video in self.videos:
            videos.update(video.end_episode())
        names = (POSE, GNSS_POSE, ROADBOOK, ACTION, EXECUTED, TIME, DONE, COMPLETION, COLLISION, DEVIATION, REWARD)
        columns = {name: np.stack([np.asarray(r[i]) for r in rows]) for i, name in enumerate(names)}
        columns[STOP], columns[TAKEOVER] = _step_flags(entry.get("meta", {}), num_steps)
        text_of = {i: text for text, i in self.task_index.items()}
        self.episodes.append(_Episode(int(entry["index"]), dict(entry.get("meta", {})), columns, nav_ids,
                                      reference_ids, scenes, tasks, list(dict.fromkeys(text_of[i] for i in tasks)),
                                      videos, samples))

    def _features(self, num_points: int, scene_size: int | None) -> dict:
        info = self.ds.info
        n = info.num_waypoints
        num_roadbook = int(round(ROADBOOK_HORIZON_M / ROADBOOK_STEP_M))
        features = {key: video.feature() for key, video in zip(self.keys, self.videos)}
        features.update({
            POSE: _vector("float32", ["x", "y", "yaw"]), GNSS_POSE: _vector("float32", ["x", "y", "yaw"]),
            NAV_ROUTE: _vector("float32", _point_names(num_points)),
            REFERENCE_ROUTE: _vector("float32", _point_names(num_points)),
            ROADBOOK: _vector("float32", _point_names(num_roadbook, first=1))})
        if scene_size is not None:
            features[SCENE] = _vector("float32", [f"scene{i}" for i in range(scene_size)])
        features.update({
            ACTION: _vector("float32", _pose_names(n)), EXECUTED: _vector("float32", _pose_names(n)),
            TIME: _scalar("float64"), DONE: _scalar("bool"), REWARD: _scalar("float32"),
            COMPLETION: _scalar("float64"), COLLISION: _scalar("bool"), DEVIATION: _scalar("bool"),
            STOP: _scalar("bool"), TAKEOVER: _scalar("bool"),
            "timestamp": _scalar("float32"), "frame_index": _scalar("int64"), "episode_index": _scalar("int64"),
            "index": _scalar("int64"), "task_index": _scalar("int64")})
        return features

    def _frame_columns(self, position: int, first_index: int, num_points: int,
                       scene_size: int | None) -> dict[str, np.ndarray]:
        """Every non-video feature of episode ``position``'s frames: {feature: (T, ...)}."""
        episode = self.episodes[position]
        num_steps = len(episode.tasks)
        columns = dict(episode.columns)
        padded = {}

        def route(rid):
            if rid not in padded:
                xy = self.ds.route(rid)
                padded[rid] = np.concatenate([xy, np.repeat(xy[-1:], num_points - len(xy), 0)]).ravel()
            return padded[rid]

        columns[NAV_ROUTE] = np.stack([route(r) for r in episode.nav_ids])
        columns[REFERENCE_ROUTE] = np.stack([route(r) for r in episode.reference_ids])
        if scene_size is not None:
            columns[SCENE] = np.stack([np.full(scene_size, np.nan) if s is None else s for s in episode.scenes])
        frame = np.arange(num_steps)
        columns.update({"timestamp": frame / self.fps, "frame_index": frame,
                        "episode_index": np.full(num_steps, position), "index": first_index + frame,
                        "task_index": np.asarray(episode.tasks)})
        return columns

    def finish(self) -> dict:
        """Closes the videos and writes the tables and metadata; returns info.json's content."""
        for video in self.videos:
            video.close()
        routes = {r for e in self.episodes for r in e.nav_ids + e.reference_ids}
        num_points = max(len(self.ds.route(r)) for r in routes)
        scene_sizes = {np.size(s) for e in self.episodes for s in e.scenes if s is not None}
        if len(scene_sizes) > 1:
            raise ValueError(f"scene: steps hold scene features of sizes {sorted(scene_sizes)}; expected one size")
        scene_size = scene_sizes.pop() if scene_sizes else None
        features = self._features(num_points, scene_size)
        columns = {name: f for name, f in features.items() if f["dtype"] != "video"}
        row_bytes = sum(np.dtype(f["dtype"]).itemsize * int(np.prod(f["shape"])) for f in columns.values())
        rows, stats = [], []
        data_file, data_bytes, first_index = 0, 0, 0
        writer = None
        for position, episode in enumerate(self.episodes):
            num_steps = len(episode.tasks)
            if writer is not None and data_bytes + num_steps * row_bytes > DATA_FILE_MB * 2 ** 20:
                writer.close()
                writer, data_file, data_bytes = None, data_file + 1, 0
            values = self._frame_columns(position, first_index, num_points, scene_size)
            table = pa.table({name: _arrow_column(values[name], f) for name, f in columns.items()})
            if writer is None:
                path = os.path.join(self.root, DATA_PATH.format(**_file_numbers(data_file)))
                os.makedirs(os.path.dirname(path), exist_ok=True)
                writer = pq.ParquetWriter(path, table.schema, compression="snappy")
            writer.write_table(table)
            data_bytes += num_steps * row_bytes
            episode_stats = {name: _stats(np.reshape(values[name], (num_steps, -1))) for name in columns}
            episode_stats.update({key: _image_stats(frames) for key, frames in episode.image_samples.items()})
            episode_stats = {k: v for k, v in episode_stats.items() if v is not None}
            stats.append(episode_stats)
            numbers = _file_numbers(data_file)
            row = {"episode_index": position, "tasks": episode.task_texts, "length": num_steps,
                   "dataset_from_index": first_index, "dataset_to_index": first_index + num_steps,
                   "data/chunk_index": numbers["chunk_index"], "data/file_index": numbers["file_index"],
                   **episode.videos, "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0,
                   INDEX_COLUMN: episode.index, META_COLUMN: json.dumps(episode.meta, allow_nan=False)}
            row.update({f"stats/{key}/{k}": v.tolist() for key, s in episode_stats.items() for k, v in s.items()})
            rows.append(row)
            first_index += num_steps
        writer.close()
        path = os.path.join(self.root, EPISODES_PATH.format(**_file_numbers(0)))
        os.makedirs(os.path.dirname(path), exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows), path, compression="snappy")
        _write_tasks(os.path.join(self.root, TASKS), self.task_index)
        keys = {key for s in stats for key in s}
        E.atomic_write_json(os.path.join(self.root, STATS), _json_stats(
            {key: _aggregate([s[key] for s in stats if key in s]) for key in features if key in keys}))
        info = {"codebase_version": CODEBASE_VERSION, "robot_type": None, "total_episodes": len(self.episodes),
                "total_frames": first_index, "total_tasks": len(self.task_index), "chunks_size": CHUNKS_SIZE,
                "data_files_size_in_mb": DATA_FILE_MB, "video_files_size_in_mb": VIDEO_FILE_MB, "fps": self.fps,
                "splits": {self.ds.info.split: f"0:{len(self.episodes)}"}, "data_path": DATA_PATH,
                "video_path": VIDEO_PATH, "features": features,
                INFO_KEY: {"dataset": self.ds.info.to_json(), "instruction": INSTRUCTION,
                           "roadbook": {"horizon_m": ROADBOOK_HORIZON_M, "step_m": ROADBOOK_STEP_M}}}
        E.atomic_write_json(os.path.join(self.root, INFO), info)
        return info


def _arrow_column(values: np.ndarray, feature: Mapping[str, Any]):
    """A feature's (T, ...) values as an arrow column: a scalar for shape (1,), else a fixed-size list."""
    flat = np.asarray(values).astype(feature["dtype"])
    size = int(np.prod(feature["shape"]))
    if size == 1:
        return pa.array(flat.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.reshape(-1)), size)


def _write_tasks(path: str, task_index: Mapping[str, int]) -> None:
    """meta/tasks.parquet as LeRobot reads it (``pandas.read_parquet``): the task text is the
    frame's index (pandas metadata on the schema), ``task_index`` its one column."""
    tasks = sorted(task_index, key=task_index.get)
    pandas_metadata = {
        "index_columns": ["task"],
        "column_indexes": [{"name": None, "field_name": None, "pandas_type": "unicode", "numpy_type": "object",
                            "metadata": {"encoding": "UTF-8"}}],
        "columns": [{"name": "task_index", "field_name": "task_index", "pandas_type": "int64",
                     "numpy_type": "int64", "metadata": None},
                    {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                     "metadata": None}],
        "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    table = pa.table({"task_index": pa.array([task_index[t] for t in tasks], pa.int64()),
                      "task": pa.array(tasks, pa.string())})
    pq.write_table(table.replace_schema_metadata({"pandas": json.dumps(pandas_metadata)}), path)


def export_dataset(root: str, out: str, *, video_codec: str = "av1") -> dict:
    """Writes the episode dataset at ``root`` (a collection or a drive recording) as a
    LeRobotDataset v3.0 at ``out`` (a new or empty folder, filled once the export is complete;
    see the module doc for what it holds). ``video_codec``: one of ``VIDEO_CODECS``. Returns a
    summary: out, episodes, frames, fps, cameras, tasks, video_codec."""
    require_extra()
    _check_out(out)
    ds = E.open_dataset(root)
    fps = frames_per_second(ds.info.decision_dt_s)
    codec = _video_codec(video_codec, ds.info.cameras)
    for camera in ds.info.cameras:
        camera_key(camera.name)
    if ds.num_episodes == 0:
        raise ValueError(f"dataset {root}: holds no episodes; expected at least one to export")
    try:
        with _staged(out) as staging:
            exporter = _Exporter(ds, staging, codec, fps)
            for position in range(ds.num_episodes):
                exporter.add_episode(position)
            info = exporter.finish()
    finally:
        ds.close()
    return {"out": str(out), "episodes": info["total_episodes"], "frames": info["total_frames"], "fps": fps,
            "cameras": exporter.keys, "tasks": info["total_tasks"], "video_codec": video_codec}


# ----------------------------------------------------------------------------- import

def parse_mapping(entries: Sequence[str]) -> dict[str, str]:
    """``FIELD=FEATURE[start:stop]`` entries (each may hold several, comma-separated) ->
    {field: selection}; ValueError for an entry that is not of that form."""
    mapping = {}
    for entry in entries:
        for item in filter(None, (part.strip() for part in entry.split(","))):
            field, sep, selection = item.partition("=")
            if not sep or not field.strip() or not selection.strip():
                raise ValueError(f"mapping: expected FIELD=FEATURE (e.g. pose=observation.state[:3]), got {item!r}")
            mapping[field.strip()] = selection.strip()
    return mapping


def read_mapping_file(path: str) -> dict[str, str]:
    """A JSON mapping file {field: selection} (data only)."""
    mapping = E.load_json(path, "mapping file")
    if not isinstance(mapping, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in mapping.items()):
        raise ValueError(f"{path}: expected a JSON object of field names to feature names, "
                         f"e.g. {{\"pose\": \"observation.state[:3]\"}}")
    return mapping


def _feature_size(feature: Mapping[str, Any]) -> int:
    return int(np.prod(feature["shape"]))


def _select(field: str, text: str, features: Mapping[str, Mapping]) -> tuple[str, np.ndarray]:
    """A mapping's ``FEATURE`` or ``FEATURE[start:stop]`` / ``FEATURE[i]`` -> (feature, indices
    into its flattened per-frame values)."""
    match = _SELECTION.fullmatch(text)
    if match is None:
        raise ValueError(f"mapping {field}: expected FEATURE, FEATURE[start:stop] or FEATURE[i], got {text!r}")
    name = match["feature"]
    if name not in features:
        raise ValueError(f"mapping {field}: the dataset has no feature {name!r}; expected one of {sorted(features)}")
    size = _feature_size(features[name])
    every = np.arange(size)
    if match["colon"]:
        start, stop = (int(v) if v else None for v in (match["start"], match["stop"]))
        indices = every[start:stop]
    elif match["start"] is not None:
        if not match["start"] or not -size <= int(match["start"]) < size:
            raise ValueError(f"mapping {field}: {text!r} selects no value of {name} (size {size})")
        indices = every[[int(match["start"])]]
    else:
        indices = every
    if not len(indices):
        raise ValueError(f"mapping {field}: {text!r} selects no value of {name} (size {size})")
    return name, indices


def default_mapping(features: Mapping[str, Mapping]) -> dict[str, str]:
    """The mapping of an export of ``export_dataset``: its cameras and every field it holds."""
    mapping = {IMAGE_FIELD + key[len(IMAGE_PREFIX):]: key for key, f in features.items()
               if key.startswith(IMAGE_PREFIX) and f.get("dtype") in ("video", "image")}
    mapping.update({field: name for field, name in FIELDS.items() if name in features})
    return mapping


def resolve_mapping(mapping: Mapping[str, str], features: Mapping[str, Mapping]) -> dict[str, tuple[str, np.ndarray]]:
    """{field: (feature, indices)} of a mapping checked against a LeRobot dataset's features:
    every field known, every feature there, cameras video or image features, ``pose`` and
    ``gnss_pose`` 3 values, routes an even number >= 4, trajectories a multiple of 3, the
    per-frame flags and times one; ValueError naming what was wrong and what was expected."""
    cameras = [k for k, f in features.items() if isinstance(f, Mapping) and f.get("dtype") in ("video", "image")]
    if not cameras:
        raise ValueError("the dataset has no cameras (no video or image feature); expected at least one, "
                         f"its features are {sorted(features)}")
    resolved = {}
    for field, text in mapping.items():
        if field.startswith(IMAGE_FIELD):
            camera_key(field[len(IMAGE_FIELD):])
            if text not in features or features[text].get("dtype") not in ("video", "image"):
                raise ValueError(f"mapping {field}: {text!r} is not a camera of the dataset; expected one of {cameras}")
            resolved[field] = (text, None)
            continue
        if field not in FIELDS:
            raise ValueError(f"mapping: unknown field {field!r}; expected {IMAGE_FIELD}<camera> or one of "
                             f"{sorted(FIELDS)}")
        name, indices = _select(field, text, features)
        if features[name].get("dtype") in ("video", "image", "string"):
            raise ValueError(f"mapping {field}: {name} is a {features[name]['dtype']} feature; expected numbers")
        accepts, expected = _FIELD_SIZES.get(field, _ONE_VALUE)
        if not accepts(len(indices)):
            raise ValueError(f"mapping {field}: {text!r} selects {len(indices)} values; expected {expected}")
        resolved[field] = (name, indices)
    if not any(field.startswith(IMAGE_FIELD) for field in resolved):
        raise ValueError(f"mapping: no camera; expected {IMAGE_FIELD}<camera>=<feature> for at least one of {cameras}")
    missing = [field for field in REQUIRED_FIELDS if field not in resolved]
    if missing:
        raise ValueError(f"mapping: {missing} missing; expected the features of the pose (world [x, y, yaw], "
                         "metres, radians) and the route (world [x0, y0, x1, ...], metres)")
    if "trajectory" in resolved and "executed_trajectory" in resolved and \
            len(resolved["trajectory"][1]) != len(resolved["executed_trajectory"][1]):
        raise ValueError("mapping: trajectory and executed_trajectory select different numbers of values; "
                         "expected the same N waypoints")
    return resolved


def _template_path(root: str, info: Mapping, key: str, **fields) -> str:
    """A file of the dataset from info.json's ``key`` template (data_path, video_path), filled
    with ``fields`` only (no attribute or item lookups) and kept inside ``root``."""
    template = info.get(key)
    try:
        parsed = list(_FORMATTER.parse(template)) if isinstance(template, str) else None
    except ValueError:
        parsed = None
    if parsed is None or any(name is not None and (name not in fields or conversion or not _SPEC.fullmatch(spec))
                             for _, name, spec, conversion in parsed):
        raise E.DatasetError(os.path.join(root, INFO), None, f"{key}: expected a path template of "
                             f"{sorted('{' + name + '}' for name in fields)}, got {template!r}")
    relative = os.path.normpath(template.format(**fields))
    if relative == os.pardir or relative.startswith(os.pardir + os.sep) or os.path.isabs(relative):
        raise E.DatasetError(os.path.join(root, INFO), None, f"{key}: {template!r} leads outside the dataset")
    return os.path.join(root, relative)


class _VideoFrames:
    """The frames of one video file read forward: ``at(t)`` is the frame nearest ``t`` seconds,
    within half a frame period; a time before the last one read reopens the file."""

    def __init__(self, path: str, fps: float):
        if not os.path.exists(path):
            raise E.DatasetError(path, None, "video file is missing")
        self.path, self.half = path, 0.5 / fps
        self.container = None
        self._open()

    def _open(self) -> None:
        self.close()
        self.container = av.open(self.path)
        stream = self.container.streams.video[0]
        stream.thread_type = "AUTO"
        self.frames = self.container.decode(stream)
        self.current, self.upcoming = None, next(self.frames, None)

    def at(self, t: float) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""
        if self.current is not None and t < self.current.time - self.half:
            self._open()
        while self.upcoming is not None and self.upcoming.time <= t + self.half:
            self.current, self.upcoming = self.upcoming, next(self.frames, None)
        if self.current is None or abs(self.current.time - t) > self.half:
            raise E.DatasetError(self.path, None, f"no frame within {self.half:.3g} s of {t:.4f} s")
        return self.current.to_ndarray(format="rgb24")

    def close(self) -> None:
        if self.container is not None:
            self.container.close()
            self.container = None


def _route_points(flat: np.ndarray) -> np.ndarray:
    """(M', 2) float32 of a (2M,) route feature without its padding: trailing points that repeat
    the one before them, or are not finite."""
    xy = np.asarray(flat, np.float32).reshape(-1, 2)
    last = len(xy)
    while last > 1 and (not np.isfinite(xy[last - 1]).all() or np.array_equal(xy[last - 1], xy[last - 2])):
        last -= 1
    return xy[:last]


def _column(table, name: str) -> np.ndarray:
    """A numeric feature's per-frame values: (T, D), D its flattened size."""
    column = table.column(name).combine_chunks()
    if pa.types.is_fixed_size_list(column.type):
        return column.flatten().to_numpy(zero_copy_only=False).reshape(len(column), -1)
    if pa.types.is_list(column.type) or pa.types.is_large_list(column.type):
        return np.asarray(column.to_pylist()).reshape(len(column), -1)
    return column.to_numpy(zero_copy_only=False).reshape(-1, 1)


def _decode_embedded(value, where: str) -> np.ndarray:
    """An image feature's parquet value ({bytes, path}) -> (H, W, 3) uint8 RGB."""
    data = value.get("bytes") if isinstance(value, dict) else None
    if not data:
        raise ValueError(f"{where}: the image holds no embedded bytes (an image stored by path is not read)")
    return E.decode_image(data)


class _Importer:
    """Reads a LeRobot dataset's episodes into a ``DatasetWriter`` (``import_dataset``)."""

    def __init__(self, root: str, info: Mapping, fields: Mapping[str, tuple[str, np.ndarray]],
                 dataset_info: E.DatasetInfo, stride: int, own: bool):
        self.root, self.info, self.fields, self.stride, self.own = root, info, fields, stride, own
        self.dataset_info, self.fps = dataset_info, float(info["fps"])
        self.cameras = [name for field, (name, _) in fields.items() if field.startswith(IMAGE_FIELD)]
        self.size = (dataset_info.cameras[0].height, dataset_info.cameras[0].width)
        self.table_path, self.table = None, None
        self.videos: dict[str, _VideoFrames] = {}

    def _frames(self, row: Mapping) -> Any:
        """The data rows of an episode of the episodes table, by frame_index."""
        path = _template_path(self.root, self.info, "data_path", chunk_index=int(row["data/chunk_index"]),
                              file_index=int(row["data/file_index"]))
        if path != self.table_path:
            if not os.path.exists(path):
                raise E.DatasetError(path, None, "data file is missing")
            self.table, self.table_path = pq.read_table(path), path
        frames = self.table.filter(pc.equal(self.table.column("episode_index"), int(row["episode_index"])))
        frames = frames.sort_by("frame_index")
        if frames.num_rows != int(row["length"]):
            raise E.DatasetError(path, None, f"episode {row['episode_index']}: {frames.num_rows} frames, the "
                                 f"episodes table says {row['length']}")
        return frames

    def _values(self, frames, field: str) -> np.ndarray | None:
        if field not in self.fields:
            return None
        name, indices = self.fields[field]
        return _column(frames, name)[:, indices]

    def _video(self, key: str, row: Mapping) -> _VideoFrames:
        path = _template_path(self.root, self.info, "video_path", video_key=key,
                              chunk_index=int(row[f"videos/{key}/chunk_index"]),
                              file_index=int(row[f"videos/{key}/file_index"]))
        if key not in self.videos or self.videos[key].path != path:
            if key in self.videos:
                self.videos[key].close()
            self.videos[key] = _VideoFrames(path, self.fps)
        return self.videos[key]

    def close(self) -> None:
        for video in self.videos.values():
            video.close()

    def write_episode(self, writer: E.DatasetWriter, row: Mapping) -> None:
        """Commits one episode (a row of the episodes table): its routes and numbers read first,
        its camera frames decoded as its steps are written."""
        position = int(row["episode_index"])
        index = int(row[INDEX_COLUMN]) if self.own and row.get(INDEX_COLUMN) is not None else position
        frames = self._frames(row)
        where = f"{self.root}: episode {position}"
        total = frames.num_rows
        kept = np.arange(0, total, self.stride)
        timestamps = _column(frames, "timestamp")[:, 0].astype(np.float64)
        recorded = self._values(frames, "time_s")
        track_time = timestamps if recorded is None else recorded[:, 0].astype(np.float64)
        poses = self._values(frames, "pose").astype(np.float64)
        if not np.isfinite(poses).all():
            bad = int(np.flatnonzero(~np.isfinite(poses).all(1))[0])
            raise ValueError(f"{where} frame {bad}: pose {poses[bad].tolist()} is not finite")
        n = self.dataset_info.num_waypoints
        trajectory = self._values(frames, "trajectory")
        if trajectory is None:
            if total > 1 and not np.all(np.diff(track_time) > 0):
                raise ValueError(f"{where}: frame times do not increase; expected them to, to label the "
                                 "trajectories from the poses ahead")
            trajectory = future_trajectories(track_time, poses, track_time[kept], n,
                                             self.dataset_info.decision_dt_s).reshape(len(kept), -1)
        else:
            trajectory = trajectory[kept]
        executed = self._values(frames, "executed_trajectory")
        executed = trajectory if executed is None else executed[kept]
        routes, nav_ids, reference_ids = {}, [], []
        for field, kind, ids in (("route", "nav", nav_ids), ("reference_route", "reference", reference_ids)):
            source = field if field in self.fields else "route"
            values, seen = self._values(frames, source), {}
            for k in kept:
                xy = _route_points(values[k])
                key = xy.tobytes()
                if key not in seen:
                    geometry.check_polyline(xy, f"{where} frame {k}: {self.fields[source][0]}")
                    seen[key] = E.route_id(index, kind if not seen else f"{kind}-{len(seen) + 1}")
                    routes[seen[key]] = xy.tolist()
                ids.append(seen[key])
        flags = {f: self._values(frames, f) for f in ("done", "collision", "deviation", "stop", "takeover")}
        flags = {f: None if v is None else v[:, 0].astype(bool) for f, v in flags.items()}
        completion = self._values(frames, "completion")
        gnss, scene = self._values(frames, "gnss_pose"), self._values(frames, "scene")
        meta = self._meta(row, kept, flags)

        def interval_any(values):
            return np.zeros(len(kept), bool) if values is None else np.logical_or.reduceat(values, kept)

        done, collision, deviation = (interval_any(flags[f]) for f in ("done", "collision", "deviation"))
        gain = np.zeros(len(kept)) if completion is None else np.add.reduceat(
            completion[:, 0].astype(np.float64), kept)
        time_s = track_time[kept] - (track_time[0] if recorded is None else 0.0)

        def steps() -> Iterator[bytes]:
            embedded = {name: frames.column(name).to_pylist() for name in self.cameras
                        if self.info["features"][name]["dtype"] == "image"}
            for t, k in enumerate(kept):
                images = []
                for name in self.cameras:
                    if name in embedded:
                        image = _decode_embedded(embedded[name][k], f"{where} frame {k}: {name}")
                    else:
                        image = self._video(name, row).at(float(row[f"videos/{name}/from_timestamp"]) + timestamps[k])
                    if image.shape[:2] != self.size:
                        image = cv2.resize(image, (self.size[1], self.size[0]), interpolation=cv2.INTER_AREA)
                    images.append(image)
                step = E.StepRecord(
                    images=np.stack(images), pose=poses[k].astype(np.float32),
                    gnss_pose=None if gnss is None or not np.isfinite(gnss[k]).all() else gnss[k].astype(np.float32),
                    reference_route_id=reference_ids[t], nav_route_id=nav_ids[t],
                    action=executed[t].reshape(n, 3).astype(np.float32),
                    expert_trajectory=trajectory[t].reshape(n, 3).astype(np.float32),
                    reward_terms=E.RewardTerms(float(gain[t]), bool(collision[t]), bool(deviation[t])),
                    done=bool(done[t]), time_s=float(time_s[t]),
                    scene=None if scene is None or not np.isfinite(scene[k]).all() else scene[k].astype(np.float32))
                writer.check_step(t, step, routes)
                yield E.encode_step(step, episode=index, index=t, codec=self.dataset_info.image_codec)

        writer.commit_records(index, steps(), len(kept), routes, meta)

    def _meta(self, row: Mapping, kept: np.ndarray, flags: Mapping[str, np.ndarray | None]) -> dict:
        """The episode's meta: an export's own (its per-step extras at the kept steps), else where
        it came from; with per-step extras of the stops and takeovers when it has none."""
        if self.own and row.get(META_COLUMN) is not None:
            try:
                meta = json.loads(row[META_COLUMN])
            except json.JSONDecodeError as e:
                raise ValueError(f"{self.root}: episode {row['episode_index']}: {META_COLUMN}: {e}") from None
            if not isinstance(meta, dict):
                raise ValueError(f"{self.root}: episode {row['episode_index']}: {META_COLUMN}: expected a JSON object")
        else:
            meta = {"lerobot": {"episode_index": int(row["episode_index"]), "tasks": list(row.get("tasks") or [])}}
        extras = meta.get(E.STEP_EXTRAS)
        if isinstance(extras, list):
            meta[E.STEP_EXTRAS] = [extras[k] if k < len(extras) else {} for k in kept]
        elif (flags["stop"] is not None and flags["stop"].any()) or (flags["takeover"] is not None
                                                                     and flags["takeover"].any()):
            stop_name = self.fields["stop"][0] if "stop" in self.fields else None
            meta[E.STEP_EXTRAS] = [
                {"stop": stop_name if flags["stop"] is not None and flags["stop"][k] else None,
                 "takeover": bool(flags["takeover"] is not None and flags["takeover"][k])} for k in kept]
        return meta


def read_info(root: str) -> dict:
    """A LeRobotDataset v3.x's meta/info.json; DatasetError when it is missing, malformed or of
    another version."""
    path = os.path.join(root, INFO)
    info = E.load_json(path, "LeRobot dataset info")
    if not isinstance(info, dict) or not isinstance(info.get("features"), dict):
        raise E.DatasetError(path, None, "expected a JSON object with features")
    for name, feature in info["features"].items():
        shape = feature.get("shape") if isinstance(feature, dict) else None
        if not (isinstance(feature, dict) and isinstance(feature.get("dtype"), str) and isinstance(shape, list)
                and all(type(d) is int and d >= 1 for d in shape)):
            raise E.DatasetError(path, None, f"features[{name!r}]: expected {{dtype, shape: [sizes >= 1]}}, "
                                 f"got {feature!r}")
    version = info.get("codebase_version")
    if not (isinstance(version, str) and version.startswith("v3.")):
        raise E.DatasetError(path, None, f"codebase_version: expected a LeRobotDataset v3.0, got {version!r} "
                             "(LeRobot's convert_dataset_v21_to_v30 converts a v2.1 dataset)")
    for key in ("fps", "data_path"):
        if key not in info:
            raise E.DatasetError(path, None, f"lacks the field {key!r}")
    if not (isinstance(info["fps"], (int, float)) and info["fps"] > 0):
        raise E.DatasetError(path, None, f"fps: expected a number > 0, got {info['fps']!r}")
    return info


def _episode_rows(root: str) -> list[dict]:
    """The episodes table's rows (their statistics left out), by episode_index."""
    folder = os.path.join(root, EPISODES_DIR)
    paths = sorted(os.path.join(folder, chunk, name) for chunk in sorted(os.listdir(folder))
                   if os.path.isdir(os.path.join(folder, chunk))
                   for name in os.listdir(os.path.join(folder, chunk)) if name.endswith(".parquet")) \
        if os.path.isdir(folder) else []
    if not paths:
        raise E.DatasetError(folder, None, "holds no episodes table (chunk-*/file-*.parquet)")
    rows = []
    for path in paths:
        columns = [name for name in pq.read_schema(path).names if not name.startswith("stats/")]
        rows.extend(pq.read_table(path, columns=columns).to_pylist())
    return sorted(rows, key=lambda r: int(r["episode_index"]))


def _own_info(root: str, info: Mapping) -> E.DatasetInfo | None:
    """The episode dataset info an export of ``export_dataset`` keeps in info.json, or None."""
    own = info.get(INFO_KEY)
    if own is None:
        return None
    if not isinstance(own, dict) or not isinstance(own.get("dataset"), dict):
        raise E.DatasetError(os.path.join(root, INFO), None, f"{INFO_KEY}: expected {{dataset: the dataset info}}")
    return E.DatasetInfo.from_json(own["dataset"], f"{os.path.join(root, INFO)}: {INFO_KEY}.dataset")


def _step_frames(info: Mapping, own: E.DatasetInfo | None, decision_dt_s: float | None) -> tuple[float, int]:
    """(seconds between steps, frames per step): ``decision_dt_s``, else the export's own, else
    one frame; ValueError when it is not a whole number of frames."""
    fps = float(info["fps"])
    dt = decision_dt_s if decision_dt_s is not None else (own.decision_dt_s if own else 1.0 / fps)
    stride = int(round(dt * fps))
    if stride < 1 or abs(dt * fps - stride) > 1e-6:
        raise ValueError(f"decision_dt_s: expected a whole number of the dataset's frames (1 / {fps:g} s), "
                         f"got {dt} s")
    return dt, stride


def _frame_size(name: str, feature: Mapping) -> tuple[int, int]:
    """(H, W) of a camera feature: its video info's, else its shape's, (H, W, 3) or (3, H, W)
    (datasets name the axes of either inconsistently)."""
    video = feature.get("info") if isinstance(feature.get("info"), dict) else {}
    if isinstance(video.get("video.height"), int) and isinstance(video.get("video.width"), int):
        return video["video.height"], video["video.width"]
    shape = feature["shape"]
    if len(shape) == 3 and shape[2] == 3:
        return shape[0], shape[1]
    if len(shape) == 3 and shape[0] == 3:
        return shape[1], shape[2]
    raise ValueError(f"{name}: shape {shape}; expected (height, width, 3) or (3, height, width)")


def _cameras(info: Mapping, fields: Mapping, own: E.DatasetInfo | None, image_size: tuple[int, int] | None,
             hfov_deg: float) -> tuple[E.CameraInfo, ...]:
    """The mapped cameras, in the mapping's order: an export's own (at ``image_size``), else
    mounted by their name (``CAMERA_AZIMUTHS``) with ``hfov_deg``; ValueError when their sizes differ."""
    own_cameras = {c.name: c for c in own.cameras} if own else {}
    cameras = []
    for field, (name, _) in fields.items():
        if not field.startswith(IMAGE_FIELD):
            continue
        camera = field[len(IMAGE_FIELD):]
        height, width = image_size or _frame_size(name, info["features"][name])
        if camera in own_cameras:
            cameras.append(dataclasses.replace(own_cameras[camera], height=height, width=width))
        elif camera in CAMERA_AZIMUTHS:
            cameras.append(E.CameraInfo(camera, CAMERA_AZIMUTHS[camera], height, width, hfov_deg))
        else:
            raise ValueError(f"mapping {field}: camera {camera!r} has no known mounting; expected one of "
                             f"{sorted(set(CAMERA_AZIMUTHS) | set(own_cameras))}")
    sizes = {(c.height, c.width) for c in cameras}
    if len(sizes) > 1:
        raise ValueError(f"cameras: of sizes {sorted(sizes)}; expected one size (pass an image size to resize them)")
    return tuple(cameras)


def import_dataset(root: str, out: str, *, mapping: Mapping[str, str] | None = None, source: str | None = None,
                   split: str | None = None, decision_dt_s: float | None = None, num_waypoints: int | None = None,
                   image_size: tuple[int, int] | None = None, image_codec: str | None = None,
                   hfov_deg: float = 90.0) -> dict:
    """Reads the LeRobotDataset v3.0 at ``root`` into an episode dataset at ``out`` (a new or empty
    folder, filled once the import is complete); returns its manifest.

    mapping: {field: feature selection} (``resolve_mapping``) over ``default_mapping`` for an
      export of ``export_dataset``; a dataset of another origin needs its cameras
      (``image.<camera>``: front, left, right or rear), ``pose`` (world [x, y, yaw], metres,
      radians) and ``route`` (world [x0, y0, x1, ...] metres, padded by repeating the last point
      or with NaN). Without ``trajectory`` the label of a step is the recorded poses 1..N
      decisions ahead (egocentric).
    source / split: the episode dataset's (default: an export's own, else "teleop" / "train").
    decision_dt_s: seconds between steps, a whole number of frames (default: an export's own, else
      one frame). The frames between steps are skipped (their reward terms summed into the step);
      when it is more than one frame, the labels are made from the poses ahead (a mapped
      trajectory, timed at the frames, is refused; an export's own is left out).
    num_waypoints: N of labels made from the poses ahead (default: an export's own, else 8).
    image_size: (H, W) to resize every camera to (needed when their sizes differ).
    image_codec: the episode dataset's image codec (default: an export's own, else png).
    hfov_deg: horizontal field of view of cameras the dataset does not describe, degrees.
    """
    require_extra()
    _check_out(out)
    info = read_info(root)
    own = _own_info(root, info)
    if own is None and not mapping:
        raise ValueError(f"{root}: not an export of urbanvla_jax, so a mapping is needed: its cameras, pose and "
                         "route, e.g. image.front=observation.images.cam_high,pose=observation.state[:3],"
                         "route=observation.route")
    dt, stride = _step_frames(info, own, decision_dt_s)
    combined = {**(default_mapping(info["features"]) if own else {}), **dict(mapping or {})}
    if stride > 1:
        for field in ("trajectory", "executed_trajectory"):
            if field in (mapping or {}):
                raise ValueError(f"mapping {field}: the labels of steps {stride} frames apart are made from the poses "
                                 f"ahead; expected no {field} with decision_dt_s {dt}")
            combined.pop(field, None)
    fields = resolve_mapping(combined, info["features"])
    for field, (name, _) in fields.items():
        if field.startswith(IMAGE_FIELD) and info["features"][name]["dtype"] == "video" and "video_path" not in info:
            raise E.DatasetError(os.path.join(root, INFO), None, f"{name} is a video feature; expected a video_path")
    cameras = _cameras(info, fields, own, image_size, hfov_deg)
    if "trajectory" in fields:
        num_waypoints = len(fields["trajectory"][1]) // 3
    elif num_waypoints is None:
        num_waypoints = own.num_waypoints if own else 8
    if own:
        dataset_info = dataclasses.replace(own, cameras=cameras, decision_dt_s=dt, num_waypoints=num_waypoints,
                                           source=source or own.source, split=split or own.split,
                                           image_codec=image_codec or own.image_codec)
    else:
        attributes = {"lerobot": {"codebase_version": info["codebase_version"], "robot_type": info.get("robot_type"),
                                  "fps": info["fps"], "mapping": combined}}
        dataset_info = E.DatasetInfo(source=source or "teleop", split=split or "train", cameras=cameras,
                                     decision_dt_s=dt, num_waypoints=num_waypoints, image_codec=image_codec or "png",
                                     attributes=attributes)
    rows = _episode_rows(root)
    importer = _Importer(root, info, fields, dataset_info, stride, own is not None)
    try:
        with _staged(out) as staging:
            writer = E.DatasetWriter(staging, dataset_info)
            for row in rows:
                importer.write_episode(writer, row)
            manifest = writer.finalize()
    finally:
        importer.close()
    return manifest
