"""Episodes on disk: array_record shards (one record per decision step) + a JSON manifest.

Layout of a dataset directory::

    manifest.json                    written last, atomically: the dataset is complete iff it exists
    routes.json                      {route_id: [[x, y], ...]} world-frame polylines (metres), once per
                                     episode: its reference and nav-app routes and its driven path
    shards/episode_000012.array_record   the steps of episode 12, in order
    shards/episode_000012.json           per-episode side file (routes, length, episode info)
    shards/.partial-episode_000013/      an episode being written step by step (``EpisodeStream``):
                                         meta.json, step_000000.record, ..., extras.jsonl; not part
                                         of the dataset until committed
    damaged/episode_000004/              an episode whose files failed their checks, moved out whole
                                         with a problem.json (``DatasetWriter.set_aside``)

A shard and its side file are each written to a temporary name and renamed; the shard is the
commit marker, so an interrupted writer leaves either a whole episode or nothing. The manifest
(episode index -> record range, cameras, source, split, reward weights, statistics) is rebuilt
from the committed shards by `DatasetWriter.finalize`.

Records are serialised without pickle: ``crc32 (4 bytes, little endian) + msgpack``; numpy
arrays are msgpack ext values holding ``(dtype, shape, bytes)`` with only numeric dtypes accepted.
Camera images are encoded per camera with opencv (``png`` lossless, ``jpeg`` or ``raw``; see
BENCHMARKS.md "Episode image codec" for the measurement behind the default).

Validate a dataset: ``python -m urbanvla_jax.data.episodes DIR [--skip-bad]``.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import struct
import tempfile
import time
import warnings
import zlib
from typing import Any, Iterable, Iterator, Mapping, Sequence

import cv2
import msgpack
import numpy as np
from array_record.python.array_record_module import ArrayRecordReader, ArrayRecordWriter

from urbanvla_jax.file_modes import umask

# 2: trajectories are timed (waypoint i the pose i decisions ahead, ``sim.env``); steps may hold
# the simulator's scene features.
SCHEMA_VERSION = 2
MANIFEST = "manifest.json"
ROUTES = "routes.json"
SHARDS = "shards"
IMAGE_CODECS = ("png", "jpeg", "raw")
SOURCES = ("sim", "web", "teleop")
STEP_EXTRAS = "step_extras"  # an EpisodeStream episode's per-step JSON, in its side file's meta
MISSING_EXTRAS = "extras_missing"  # the only key of a step's STEP_EXTRAS whose line was lost: why
PARTIAL_PREFIX = ".partial-"  # an EpisodeStream's folder of written, not yet committed steps
RECOVERED_END = "recovered: the recording process stopped before the episode ended"  # a recovered episode's end
DAMAGED = "damaged"  # what failed its checks, moved out of the dataset whole (DatasetWriter.set_aside)
PROBLEM = "problem.json"  # in each folder of DAMAGED: what was wrong, where it was, when it was moved
DRIVEN = "driven"  # route kind of an episode's driven path, added by DatasetWriter.finalize
DEFAULT_REWARD_WEIGHTS = {"completion": 0.5, "collision": 1.0, "deviation": 1.0}

_ND_EXT = 1
_SHARD_NAME = re.compile(r"episode_(\d+)\.array_record")
_PARTIAL_NAME = re.compile(re.escape(PARTIAL_PREFIX) + r"episode_(\d+)")
_STEP_NAME = re.compile(r"step_(\d+)\.record")
_NUMERIC_KINDS = "biuf"
_CRC = struct.Struct("<I")
_READ_CHUNK = 64  # records read at once when a writer reads an episode whole (their images' bytes are in memory)


class DatasetError(ValueError):
    """A dataset problem located by file and record index (index None: the file as a whole)."""

    def __init__(self, path: str, index: int | None, problem: str):
        self.path, self.index, self.problem = str(path), index, problem
        where = self.path if index is None else f"{self.path}[{index}]"
        super().__init__(f"{where}: {problem}")


# ----------------------------------------------------------------------------- serialisation

def _ext_default(obj):
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in _NUMERIC_KINDS:
            raise TypeError(f"only numeric arrays are stored, got dtype {obj.dtype}")
        arr = np.ascontiguousarray(obj)
        return msgpack.ExtType(_ND_EXT, msgpack.packb((arr.dtype.str, list(arr.shape), arr.tobytes())))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot serialise {type(obj).__name__}")


def _ext_hook(code, data):
    if code != _ND_EXT:
        raise ValueError(f"unknown msgpack ext type {code}")
    dtype_str, shape, raw = msgpack.unpackb(data)
    dtype = np.dtype(dtype_str)
    if dtype.kind not in _NUMERIC_KINDS:
        raise ValueError(f"non-numeric array dtype {dtype_str}")
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


def pack(obj: Any) -> bytes:
    """Serialise a tree of dicts/lists/scalars/numeric arrays to ``crc32 + msgpack`` bytes."""
    payload = msgpack.packb(obj, default=_ext_default, use_bin_type=True)
    return _CRC.pack(zlib.crc32(payload)) + payload


def unpack(data: bytes) -> Any:
    """Inverse of `pack`; raises ValueError on a checksum mismatch or malformed payload."""
    if len(data) < _CRC.size:
        raise ValueError(f"record of {len(data)} bytes is shorter than its checksum")
    (crc,) = _CRC.unpack_from(data)
    payload = memoryview(data)[_CRC.size:]
    if zlib.crc32(payload) != crc:
        raise ValueError("checksum mismatch (corrupt record)")
    return msgpack.unpackb(payload, ext_hook=_ext_hook, raw=False, strict_map_key=True)


def encode_image(image: np.ndarray, codec: str, jpeg_quality: int = 95) -> bytes | np.ndarray:
    """One (H, W, 3) uint8 RGB image -> PNG/JPEG bytes, or the array itself for ``raw``."""
    if codec == "raw":
        return np.ascontiguousarray(image)
    ext, params = (".png", [cv2.IMWRITE_PNG_COMPRESSION, 1]) if codec == "png" else (
        ".jpg", [cv2.IMWRITE_JPEG_QUALITY, jpeg_quality])
    ok, buf = cv2.imencode(ext, cv2.cvtColor(image, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f"opencv could not encode an image of shape {image.shape} as {codec}")
    return buf.tobytes()


def decode_image(data: bytes | np.ndarray) -> np.ndarray:
    """Inverse of `encode_image`: (H, W, 3) uint8 RGB."""
    if isinstance(data, np.ndarray):
        return data
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("opencv could not decode the image bytes")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


# ----------------------------------------------------------------------------- step records

@dataclasses.dataclass(frozen=True)
class RewardTerms:
    """Per-step reward terms: route-completion increment (fraction of the route) and event flags."""
    completion: float = 0.0
    collision: bool = False
    deviation: bool = False


@dataclasses.dataclass(frozen=True)
class StepRecord:
    """One decision step of an episode.

    images: (C, H, W, 3) uint8, cameras in the manifest's order.
    pose: (3,) float32 world [x, y, yaw] (metres, radians) — the true pose.
    gnss_pose: (3,) float32 world pose as a noisy GNSS receiver reports it, or None.
    reference_route_id / nav_route_id: keys into the dataset's routes (world polylines).
    action: (N, 3) float32 egocentric timed trajectory executed at this step (x fwd, y left, yaw;
      waypoint i the pose i decisions ahead).
    expert_trajectory: (N, 3) float32 the SFT target: egocentric poses 1..N decisions ahead of the
      expert's continuation from this step (a simulator branch, or the recorded future).
    reward_terms: RewardTerms of the transition from this step to the next.
    done: the episode terminated at this step (goal, corridor exit, horizon); an episode cut short
      (truncated) ends with done False.
    time_s: seconds since the episode start.
    scene: (F,) float32 the simulator's privileged scene features at this step (``sim.scene``),
      or None (real data).
    """
    images: np.ndarray
    pose: np.ndarray
    reference_route_id: str
    nav_route_id: str
    action: np.ndarray
    expert_trajectory: np.ndarray
    reward_terms: RewardTerms = RewardTerms()
    done: bool = False
    time_s: float = 0.0
    gnss_pose: np.ndarray | None = None
    scene: np.ndarray | None = None


def encode_step(step: StepRecord, *, episode: int, index: int, codec: str) -> bytes:
    """Serialise a StepRecord (plus its episode/step index for validation) to record bytes."""
    images = np.asarray(step.images)
    if images.ndim != 4 or images.shape[-1] != 3 or images.dtype != np.uint8:
        raise ValueError(f"images: expected (C, H, W, 3) uint8, got {images.shape} {images.dtype}")
    return pack({
        "episode": int(episode), "step": int(index), "time_s": float(step.time_s),
        "images": [encode_image(im, codec) for im in images],
        "pose": np.asarray(step.pose, np.float32),
        "gnss_pose": None if step.gnss_pose is None else np.asarray(step.gnss_pose, np.float32),
        "reference_route_id": str(step.reference_route_id), "nav_route_id": str(step.nav_route_id),
        "action": np.asarray(step.action, np.float32),
        "expert_trajectory": np.asarray(step.expert_trajectory, np.float32),
        "reward": {"completion": float(step.reward_terms.completion),
                   "collision": bool(step.reward_terms.collision),
                   "deviation": bool(step.reward_terms.deviation)},
        "done": bool(step.done),
        "scene": None if step.scene is None else np.asarray(step.scene, np.float32),
    })


def decode_step(data: bytes, *, decode_images: bool = True) -> tuple[dict, StepRecord]:
    """Record bytes -> (header {"episode", "step"}, StepRecord). Raises ValueError when malformed."""
    obj = unpack(data)
    if not isinstance(obj, dict):
        raise ValueError(f"record is a {type(obj).__name__}, expected a map")
    try:
        images = obj["images"]
        if decode_images:
            images = np.stack([decode_image(b) for b in images]) if images else np.zeros((0, 0, 0, 3), np.uint8)
        reward = obj["reward"]
        step = StepRecord(
            images=images, pose=obj["pose"], gnss_pose=obj["gnss_pose"],
            reference_route_id=obj["reference_route_id"], nav_route_id=obj["nav_route_id"],
            action=obj["action"], expert_trajectory=obj["expert_trajectory"],
            reward_terms=RewardTerms(float(reward["completion"]), bool(reward["collision"]),
                                     bool(reward["deviation"])),
            done=bool(obj["done"]), time_s=float(obj["time_s"]), scene=obj["scene"])
        header = {"episode": int(obj["episode"]), "step": int(obj["step"])}
    except KeyError as e:
        raise ValueError(f"record lacks the field {e.args[0]!r}") from None
    return header, step


# ----------------------------------------------------------------------------- manifest

@dataclasses.dataclass(frozen=True)
class CameraInfo:
    """A camera: name, mounting azimuth (radians CCW from forward), resolution and pinhole intrinsics."""
    name: str
    azimuth: float
    height: int
    width: int
    hfov_deg: float

    @property
    def intrinsics(self) -> dict:
        """Pinhole fx, fy, cx, cy in pixels (square pixels)."""
        fx = 0.5 * self.width / math.tan(math.radians(self.hfov_deg) / 2)
        return {"fx": fx, "fy": fx, "cx": self.width / 2, "cy": self.height / 2}

    def to_json(self) -> dict:
        return {**dataclasses.asdict(self), **self.intrinsics}

    @classmethod
    def from_json(cls, d: Mapping) -> "CameraInfo":
        return cls(str(d["name"]), float(d["azimuth"]), int(d["height"]), int(d["width"]),
                   float(d["hfov_deg"]))


@dataclasses.dataclass(frozen=True)
class DatasetInfo:
    """Dataset-wide facts recorded in the manifest.

    decision_dt_s: seconds between consecutive steps (records).
    num_waypoints: N of every action / expert_trajectory (N, 3).
    reward_weights: λ for completion, collision, deviation in r = λc·Δc − λcol·coll − λdev·dev.
    attributes: free-form JSON (e.g. the collection command's arguments).
    """
    source: str
    split: str
    cameras: tuple[CameraInfo, ...]
    decision_dt_s: float = 0.5
    num_waypoints: int = 8
    image_codec: str = "png"
    task: str = ""
    reward_weights: Mapping[str, float] = dataclasses.field(default_factory=lambda: dict(DEFAULT_REWARD_WEIGHTS))
    attributes: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        if self.source not in SOURCES:
            raise ValueError(f"source: expected one of {SOURCES}, got {self.source!r}")
        if self.image_codec not in IMAGE_CODECS:
            raise ValueError(f"image_codec: expected one of {IMAGE_CODECS}, got {self.image_codec!r}")
        if not self.cameras:
            raise ValueError("cameras: expected at least one camera, got none")
        if not (math.isfinite(self.decision_dt_s) and self.decision_dt_s > 0):
            raise ValueError(f"decision_dt_s: expected a finite number of seconds > 0, got {self.decision_dt_s}")
        if self.num_waypoints < 1:
            raise ValueError(f"num_waypoints: expected a whole number >= 1, got {self.num_waypoints}")
        if set(self.reward_weights) != set(DEFAULT_REWARD_WEIGHTS):
            raise ValueError(f"reward_weights: expected keys {sorted(DEFAULT_REWARD_WEIGHTS)}, "
                             f"got {sorted(self.reward_weights)}")

    def to_json(self) -> dict:
        return {"source": self.source, "split": self.split, "task": self.task,
                "cameras": [c.to_json() for c in self.cameras], "decision_dt_s": self.decision_dt_s,
                "num_waypoints": self.num_waypoints, "image_codec": self.image_codec,
                "reward_weights": dict(self.reward_weights), "attributes": dict(self.attributes)}

    @classmethod
    def from_json(cls, d: Mapping, where: str = "dataset info") -> "DatasetInfo":
        """The info a manifest (or ``recording.json``) holds; a field that is missing or not of
        its kind is a ``ValueError`` naming ``where`` and the field."""
        def read(key, convert, *default):
            if key not in d and not default:
                raise ValueError(f"{where}: field {key!r} is missing")
            try:
                return convert(d.get(key, *default))
            except (TypeError, ValueError) as e:
                raise ValueError(f"{where}: {key}: {e}") from None

        fields = dict(source=read("source", str), split=read("split", str), task=read("task", str, ""),
                      cameras=read("cameras", lambda cs: tuple(CameraInfo.from_json(c) for c in cs)),
                      decision_dt_s=read("decision_dt_s", float), num_waypoints=read("num_waypoints", int),
                      image_codec=read("image_codec", str),
                      reward_weights=read("reward_weights", lambda w: {str(k): float(v) for k, v in dict(w).items()}),
                      attributes=read("attributes", dict, {}))
        try:
            return cls(**fields)
        except ValueError as e:
            raise ValueError(f"{where}: {e}") from None


def _as_created(path: str) -> None:
    """Gives a temporary file (mkstemp makes them 0600) the mode a plain ``open`` would: 0666 less
    the umask, so a shared dataset cache is readable by whom the umask allows."""
    os.chmod(path, 0o666 & ~umask())


def _atomic_write_bytes(path: str, data: bytes) -> None:
    directory = os.path.dirname(path) or "."
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        _as_created(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write_records(path: str, records: Iterator[bytes]) -> None:
    """Write an array_record file of `records` to a temporary name in the same directory, then
    rename it to `path`: readers see either no file or the complete one."""
    fd, tmp = tempfile.mkstemp(dir=os.path.dirname(path) or ".", prefix=".tmp-", suffix=".array_record")
    os.close(fd)
    try:
        writer = ArrayRecordWriter(tmp, "group_size:1")
        for record in records:
            writer.write(record)
        writer.close()
        _as_created(tmp)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def atomic_write_json(path: str, obj: Any) -> None:
    """Write JSON to a temporary file in the same directory, then rename over `path`."""
    _atomic_write_bytes(path, json.dumps(obj, indent=1, allow_nan=False).encode())


def episode_stem(index: int) -> str:
    return f"episode_{index:06d}"


def route_id(episode: int, kind: str) -> str:
    """The id of an episode's route ("reference", "nav", or another kind)."""
    return f"{episode:06d}/{kind}"


# ----------------------------------------------------------------------------- writing

def _finite_route(name: str, xy) -> list:
    arr = np.asarray(xy, np.float32)
    if arr.ndim != 2 or arr.shape[1] != 2 or len(arr) < 2:
        raise ValueError(f"routes[{name!r}]: expected (M >= 2, 2) polyline, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"routes[{name!r}]: non-finite coordinates")
    return arr.tolist()


class DatasetWriter:
    """Writes episodes as committed shards and rebuilds the manifest from them.

    Episodes can be written in any order and by several processes (each episode its own files);
    `has_episode` lets an interrupted writer resume without duplicating episodes.
    """

    def __init__(self, root: str, info: DatasetInfo):
        self.root, self.info = str(root), info
        os.makedirs(os.path.join(self.root, SHARDS), exist_ok=True)

    def shard_path(self, index: int) -> str:
        return os.path.join(self.root, SHARDS, episode_stem(index) + ".array_record")

    def side_path(self, index: int) -> str:
        return os.path.join(self.root, SHARDS, episode_stem(index) + ".json")

    def has_episode(self, index: int) -> bool:
        return os.path.exists(self.shard_path(index)) and os.path.exists(self.side_path(index))

    def invalidate(self) -> None:
        """Remove the manifest so that the dataset reads as incomplete while it is being extended."""
        path = os.path.join(self.root, MANIFEST)
        if os.path.exists(path):
            os.remove(path)

    def check_step(self, t: int, step: StepRecord, route_ids) -> None:
        """ValueError naming ``steps[t]`` when its route ids are not among ``route_ids``, or its
        cameras or trajectories do not have the dataset's shapes."""
        for rid in (step.reference_route_id, step.nav_route_id):
            if rid not in route_ids:
                raise ValueError(f"steps[{t}]: route id {rid!r} not among routes {sorted(route_ids)}")
        if np.shape(step.images)[0] != len(self.info.cameras):
            raise ValueError(f"steps[{t}].images: expected {len(self.info.cameras)} cameras, "
                             f"got {np.shape(step.images)[0]}")
        for name in ("action", "expert_trajectory"):
            if np.shape(getattr(step, name)) != (self.info.num_waypoints, 3):
                raise ValueError(f"steps[{t}].{name}: expected shape ({self.info.num_waypoints}, 3), "
                                 f"got {np.shape(getattr(step, name))}")

    def write_episode(self, index: int, steps: Sequence[StepRecord], routes: Mapping[str, Any],
                      meta: Mapping[str, Any] | None = None) -> None:
        """Commit one episode: `steps` in order, `routes` {route_id: (M, 2) world polyline}.

        Every step's route ids must be among `routes`; `meta` is free-form JSON (seed, success...).
        """
        if not steps:
            raise ValueError(f"steps: episode {index} has no steps")
        routes_json = {str(k): _finite_route(k, v) for k, v in routes.items()}
        for t, step in enumerate(steps):
            self.check_step(t, step, routes_json)
        self.commit_records(index, [encode_step(step, episode=index, index=t, codec=self.info.image_codec)
                                    for t, step in enumerate(steps)], len(steps), routes_json, meta)

    def commit_records(self, index: int, records: Iterable[bytes], num_steps: int, routes_json: dict,
                       meta: Mapping[str, Any] | None) -> None:
        """Commits episode ``index`` of ``num_steps`` encoded, checked step ``records`` (``write_episode``
        checks and encodes them; they may be read lazily): the side file, then the shard, each atomically."""
        side = {"index": int(index), "num_steps": int(num_steps), "routes": routes_json, "meta": dict(meta or {})}
        atomic_write_json(self.side_path(index), side)
        atomic_write_records(self.shard_path(index), iter(records))

    def partial_path(self, index: int) -> str:
        """The folder an ``EpisodeStream`` keeps episode ``index``'s steps in until it commits."""
        return os.path.join(self.root, SHARDS, PARTIAL_PREFIX + episode_stem(index))

    def stream(self, index: int, routes: Mapping[str, Any], meta: Mapping[str, Any] | None = None) -> EpisodeStream:
        """An ``EpisodeStream`` writing episode ``index`` (not yet committed) step by step;
        ``meta`` is kept with it from the start (a recovered episode keeps it too)."""
        if self.has_episode(index) or os.path.exists(self.partial_path(index)):
            raise ValueError(f"episode {index}: already in {self.root} (committed or partial)")
        return EpisodeStream(self, index, routes, meta)

    def recover_partial(self) -> list[int]:
        """Commits every episode a killed ``EpisodeStream`` left behind as a truncated episode of
        each of its steps that validates (``EpisodeStream.commit``, ``recovered``); returns their
        indices. A folder of an episode committed already (killed before the folder was removed),
        or one holding no step file, is removed; one whose ``EpisodeStream.META`` cannot be read
        but that holds step files is set aside (``set_aside``)."""
        recovered = []
        for name in sorted(os.listdir(os.path.join(self.root, SHARDS))):
            match = _PARTIAL_NAME.fullmatch(name)
            if match is None:
                continue
            index = int(match.group(1))
            folder = self.partial_path(index)
            if self.has_episode(index):
                shutil.rmtree(folder)
                continue
            try:
                stream = EpisodeStream.reopen(self, index)
            except DatasetError as err:
                if _step_files(folder):
                    self.set_aside(f"{episode_stem(index)}-partial", [folder], err.problem)
                else:
                    shutil.rmtree(folder)
                continue
            if stream.commit(recovered=True):
                recovered.append(index)
        return recovered

    def committed_episodes(self) -> list[int]:
        indices = []
        for name in os.listdir(os.path.join(self.root, SHARDS)):
            match = _SHARD_NAME.fullmatch(name)
            if match is not None and self.has_episode(int(match.group(1))):
                indices.append(int(match.group(1)))
        return sorted(indices)

    def set_aside(self, name: str, paths: Sequence[str], problem: str) -> str:
        """Moves ``paths`` (files or folders of the dataset) whole into a new folder ``DAMAGED/name``
        (``name-2``, ... when that is taken), a hidden name made visible, beside a ``PROBLEM`` file
        saying what was wrong and where they were; warns naming the folder; returns it."""
        folder = _new_folder(os.path.join(self.root, DAMAGED), name)
        moved_from = [os.path.relpath(p, self.root) for p in paths]
        atomic_write_json(os.path.join(folder, PROBLEM), {
            "problem": problem, "moved_from": moved_from, "moved": time.strftime("%Y-%m-%dT%H:%M:%S%z")})
        for path in paths:
            os.replace(path, os.path.join(folder, os.path.basename(path).lstrip(".")))
        warnings.warn(f"{self.root}: {', '.join(moved_from)} set aside into {folder}: {problem}", stacklevel=2)
        return folder

    def damaged(self) -> list[dict]:
        """What ``set_aside`` moved into ``DAMAGED``: per folder its path (relative to the dataset)
        and its ``PROBLEM`` (problem, moved_from, moved)."""
        parent = os.path.join(self.root, DAMAGED)
        if not os.path.isdir(parent):
            return []
        found = []
        for name in sorted(os.listdir(parent)):
            try:
                problem = load_json(os.path.join(parent, name, PROBLEM), "problem file")
            except DatasetError as err:
                problem = {"problem": str(err)}
            found.append({"folder": os.path.join(DAMAGED, name), **(problem if isinstance(problem, dict) else {})})
        return found

    def _side(self, index: int) -> dict:
        path = self.side_path(index)
        side = load_json(path, "side file")
        if not (isinstance(side, dict) and isinstance(side.get("num_steps"), int) and side["num_steps"] > 0
                and isinstance(side.get("routes"), dict) and isinstance(side.get("meta"), dict)):
            raise DatasetError(path, None, "side file: expected {num_steps > 0, routes, meta}")
        return side

    def read_committed(self, index: int) -> tuple[dict, dict, dict[str, np.ndarray]]:
        """Reads committed episode ``index`` whole (every record's checksum and header; not the
        images' pixels): its manifest entry, its routes and its ``episode_numbers``. DatasetError
        naming the file (and record) that fails."""
        side = self._side(index)
        entry = {"index": index, "file": os.path.relpath(self.shard_path(index), self.root), "start": 0,
                 "stop": side["num_steps"], "meta": side["meta"]}
        one = Dataset(self.root, manifest={**self.info.to_json(), "episodes": [entry]}, routes=side["routes"])
        try:
            num_records = one.num_records(0)
            if num_records != side["num_steps"]:
                raise DatasetError(self.shard_path(index), None,
                                   f"holds {num_records} records, side file says {side['num_steps']}")
            numbers = episode_numbers(step for start in range(0, num_records, _READ_CHUNK) for step in one.read_steps(
                0, range(start, min(start + _READ_CHUNK, num_records)), decode_images=False))
        finally:
            one.close()
        return entry, side["routes"], numbers

    def finalize(self, *, expected_episodes: int | None = None, statistics_fn=None,
                 set_aside_damaged: bool = False) -> dict:
        """Rebuild routes.json and manifest.json from the committed shards (atomic; manifest last),
        reading every record once (``read_committed``).

        expected_episodes: if given, episodes 0..n-1 must all be committed (else ValueError).
        statistics_fn: optional (Dataset) -> dict merged into the computed statistics.
        set_aside_damaged: an episode that fails to read is moved whole out of the dataset
          (``set_aside``) instead of raised; the manifest's ``damaged`` lists what is set aside.
        """
        indices = self.committed_episodes()
        if expected_episodes is not None and indices != list(range(expected_episodes)):
            missing = sorted(set(range(expected_episodes)) - set(indices))
            raise ValueError(f"expected_episodes: {expected_episodes} episodes expected, missing {missing[:10]}")
        episodes, routes, numbers = [], {}, []
        for index in indices:
            try:
                entry, episode_routes, episode = self.read_committed(index)
            except DatasetError as err:
                if not set_aside_damaged:
                    raise
                self.set_aside(episode_stem(index), [self.shard_path(index), self.side_path(index)], str(err))
                continue
            episodes.append(entry)
            routes.update(episode_routes)
            numbers.append(episode)
        manifest = {"schema_version": SCHEMA_VERSION, "complete": True, **self.info.to_json(),
                    "routes_file": ROUTES, "num_episodes": len(episodes),
                    "num_steps": int(sum(e["stop"] - e["start"] for e in episodes)),
                    "episodes": episodes, "statistics": dataset_statistics(numbers)}
        # The driven path (true poses of every step) is the "true future path" HTL lifts routes from.
        for e, episode in zip(episodes, numbers):
            routes[route_id(e["index"], DRIVEN)] = episode["xy"].tolist()
        atomic_write_json(os.path.join(self.root, ROUTES), routes)
        if statistics_fn is not None:
            manifest["statistics"].update(statistics_fn(Dataset(self.root, manifest=manifest, routes=routes)))
        damaged = self.damaged()
        if damaged:
            manifest["damaged"] = damaged
        atomic_write_json(os.path.join(self.root, MANIFEST), manifest)
        return manifest


def _new_folder(parent: str, name: str) -> str:
    """Makes ``parent/name``, or ``parent/name-2``, ... when it is taken; returns it."""
    os.makedirs(parent, exist_ok=True)
    path, n = os.path.join(parent, name), 1
    while True:
        try:
            os.mkdir(path)
            return path
        except FileExistsError:
            n += 1
            path = os.path.join(parent, f"{name}-{n}")


def _step_files(folder: str) -> dict[int, str]:
    """{step index: path} of the whole step files of a partial folder (not the temporary ones)."""
    if not os.path.isdir(folder):
        return {}
    found = {}
    for name in os.listdir(folder):
        match = _STEP_NAME.fullmatch(name)
        if match is not None:
            found[int(match.group(1))] = os.path.join(folder, name)
    return found


def _extras_lines(path: str) -> tuple[dict[int, dict], list[int]]:
    """{step index: extras} of an ``EpisodeStream.EXTRAS`` file, and the numbers (from 1) of its
    lines that are not whole (cut by a kill, or damaged)."""
    by_step, cut = {}, []
    if not os.path.exists(path):
        return by_step, cut
    with open(path, "rb") as f:
        for number, line in enumerate(f, 1):
            try:
                obj = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                cut.append(number)
                continue
            if isinstance(obj, dict) and set(obj) == {"step", "extras"} and isinstance(obj["extras"], dict) \
                    and type(obj["step"]) is int:
                by_step[obj["step"]] = obj["extras"]
            elif isinstance(obj, dict):                  # a line that does not name its step: line n is step n - 1
                by_step[number - 1] = obj
            else:
                cut.append(number)
    return by_step, cut


def _record_problem(path: str, episode: int, t: int) -> str | None:
    """Why the step file of step ``t`` of ``episode`` is not a whole record of that step, or None."""
    try:
        with open(path, "rb") as f:
            header, _ = decode_step(f.read(), decode_images=False)
    except (OSError, ValueError) as err:
        return f"its record is damaged: {err}"
    if header != {"episode": episode, "step": t}:
        return f"its record is of episode {header['episode']} step {header['step']}"
    return None


@dataclasses.dataclass(frozen=True)
class PartialSteps:
    """What reading a partial folder back keeps (``read_partial``).

    files: {step index: path} of the step files found; kept: the step indices whose record
    validates, ascending (they become steps 0..K-1, their ``time_s`` as recorded); extras: the
    JSON extras of each kept step ({MISSING_EXTRAS: why} for one without a whole line);
    dropped: {step index: why} of the steps up to the last one on disk that are not kept;
    cut_lines: the numbers (from 1) of the extras lines that are not whole.
    """
    files: dict[int, str]
    kept: list[int]
    extras: list[dict]
    dropped: dict[int, str]
    cut_lines: list[int]

    @property
    def extras_missing(self) -> list[int]:
        return [t for t, e in zip(self.kept, self.extras) if MISSING_EXTRAS in e]

    @property
    def damaged_files(self) -> list[str]:
        """The step files that exist but were dropped (damaged records)."""
        return [self.files[t] for t in sorted(self.dropped) if t in self.files]

    @property
    def lost(self) -> bool:
        """Something was dropped, found without its extras, or an extras line was not whole."""
        return bool(self.dropped or self.cut_lines or self.extras_missing)

    def report(self) -> dict:
        """JSON of what was dropped and why (step indices as written), kept steps without their
        extras, and the extras lines that were not whole."""
        return {"dropped_steps": sorted(self.dropped), "why": {str(t): why for t, why in sorted(self.dropped.items())},
                "extras_missing": self.extras_missing, "cut_extras_lines": self.cut_lines}

    def summary(self) -> str:
        """One line of what was kept and what was lost, for a warning."""
        parts = [f"kept {len(self.kept)} steps"]
        if self.dropped:
            parts.append("dropped " + "; ".join(f"step {t}: {why}" for t, why in sorted(self.dropped.items())))
        if self.extras_missing:
            parts.append(f"steps {self.extras_missing} kept without extras")
        if self.cut_lines:
            parts.append(f"extras lines {self.cut_lines} not whole")
        return ", ".join(parts)

    def records(self) -> Iterator[bytes]:
        """The kept steps' records, read again one at a time, numbered 0..K-1."""
        for position, t in enumerate(self.kept):
            with open(self.files[t], "rb") as f:
                yield pack({**unpack(f.read()), "step": position})


def read_partial(folder: str, episode: int) -> PartialSteps:
    """Reads back the steps of ``episode``'s partial folder: every step file whose record
    validates is kept, with its line of extras (matched by step index, so a gap or a cut line
    shifts nothing); the steps up to the last step file (and one after it whose extras were
    written) that are not kept are dropped, each with why."""
    files = _step_files(folder)
    by_step, cut = _extras_lines(os.path.join(folder, EpisodeStream.EXTRAS))
    end = max(files, default=-1) + 1
    if end in by_step:                                 # the step being written when the writer stopped
        end += 1
    kept, dropped = [], {}
    for t in range(end):
        problem = "its record file is missing" if t not in files else _record_problem(files[t], episode, t)
        if problem is None:
            kept.append(t)
        else:
            dropped[t] = problem
    extras = [by_step.get(t, {MISSING_EXTRAS: "no whole line of extras holds this step"}) for t in kept]
    return PartialSteps(files, kept, extras, dropped, cut)


class EpisodeStream:
    """One episode written step by step, so that an interrupted writer loses at most the step
    it was writing: each ``append`` writes the step's record (its own file) and a JSON line of
    extras naming the step into the episode's partial folder, synced to disk; ``commit`` makes
    the episode's shard and side file of them (as ``write_episode`` does, atomically) and
    removes the folder. Until then the episode is not part of the dataset;
    ``DatasetWriter.recover_partial`` commits what a killed writer left."""

    STEP_SUFFIX = ".record"
    EXTRAS = "extras.jsonl"              # a line per step: {"step": index, "extras": {...}}
    META = "meta.json"                   # routes and meta, written first: a folder without it holds nothing

    def __init__(self, writer: DatasetWriter, index: int, routes: Mapping[str, Any],
                 meta: Mapping[str, Any] | None = None, *, _reopen: bool = False):
        self.writer, self.index = writer, int(index)
        self.folder = writer.partial_path(index)
        if _reopen:
            path = os.path.join(self.folder, self.META)
            saved = load_json(path, "partial episode")
            if not (isinstance(saved, dict) and isinstance(saved.get("routes"), dict)
                    and isinstance(saved.get("meta"), dict)):
                raise DatasetError(path, None, "partial episode: expected {routes, meta}")
            self.routes, self.meta = saved["routes"], saved["meta"]
            self.num_steps = max(_step_files(self.folder), default=-1) + 1
            return
        self.routes = {str(k): _finite_route(k, v) for k, v in routes.items()}
        self.meta, self.num_steps = dict(meta or {}), 0
        os.makedirs(self.folder)
        atomic_write_json(os.path.join(self.folder, self.META), {"routes": self.routes, "meta": self.meta})

    @classmethod
    def reopen(cls, writer: DatasetWriter, index: int) -> EpisodeStream:
        """The stream of a partial folder left on disk; DatasetError when its ``META`` cannot be read."""
        return cls(writer, index, {}, _reopen=True)

    def _step_path(self, t: int) -> str:
        return os.path.join(self.folder, f"step_{t:06d}{self.STEP_SUFFIX}")

    def append(self, step: StepRecord, extras: Mapping[str, Any] | None = None) -> None:
        """Writes the next step (checked as ``write_episode`` checks them) and its JSON ``extras``
        (kept per step in the side file's meta, under ``STEP_EXTRAS``)."""
        t = self.num_steps
        self.writer.check_step(t, step, self.routes)
        record = encode_step(step, episode=self.index, index=t, codec=self.writer.info.image_codec)
        line = json.dumps({"step": t, "extras": dict(extras or {})}, allow_nan=False)
        with open(os.path.join(self.folder, self.EXTRAS), "a") as f:
            f.write(line + "\n")
            f.flush()
            os.fsync(f.fileno())
        _atomic_write_bytes(self._step_path(t), record)
        self.num_steps += 1

    def commit(self, meta: Mapping[str, Any] | None = None, *, recovered: bool = False) -> bool:
        """Commits the steps on disk that validate (``read_partial``) as the episode: its meta,
        updated by ``meta``, beside the per-step extras. A ``recovered`` episode (its writer
        stopped before ending it) is ``truncated``, ``recovered``, and its ``end`` is
        ``RECOVERED_END``. What reading back dropped or found without extras is warned of and
        kept in the meta's ``recovery`` (``PartialSteps.report``; a recovered episode always has
        one). Then the partial folder is removed, or set aside when it holds damaged records.
        False (and nothing committed) when no step validates."""
        steps = read_partial(self.folder, self.index)
        ending = {"end": RECOVERED_END, "truncated": True, "recovered": True} if recovered else {}
        if recovered or steps.lost:
            ending["recovery"] = steps.report()
        if steps.lost:
            warnings.warn(f"{self.folder}: episode {self.index}: {steps.summary()}", stacklevel=2)
        if steps.kept:
            self.writer.commit_records(self.index, steps.records(), len(steps.kept), self.routes,
                                       {**self.meta, **dict(meta or {}), **ending, STEP_EXTRAS: steps.extras})
        if steps.damaged_files:
            self.writer.set_aside(f"{episode_stem(self.index)}-partial", [self.folder],
                                  f"damaged step records: {steps.summary()}")
        else:
            shutil.rmtree(self.folder)
        return bool(steps.kept)


# ----------------------------------------------------------------------------- reading

class Dataset:
    """Random access to a complete dataset's steps. Picklable (readers reopen lazily per process)."""

    def __init__(self, root: str, *, manifest: dict | None = None, routes: dict | None = None):
        self.root = str(root)
        if manifest is None:
            manifest = _load_manifest(self.root)
        self.manifest = manifest
        self.info = DatasetInfo.from_json(manifest, f"dataset {self.root}: manifest")
        self.episodes = manifest["episodes"]
        if routes is None:
            routes = load_json(os.path.join(self.root, manifest["routes_file"]), "routes file")
        self._routes = {k: np.asarray(v, np.float32) for k, v in routes.items()}
        self._readers: dict[str, ArrayRecordReader] = {}

    def __getstate__(self):
        state = dict(self.__dict__)
        state["_readers"] = {}
        return state

    @property
    def num_episodes(self) -> int:
        return len(self.episodes)

    def episode_length(self, episode: int) -> int:
        e = self.episodes[episode]
        return e["stop"] - e["start"]

    @property
    def route_ids(self) -> frozenset:
        return frozenset(self._routes)

    def route(self, rid: str) -> np.ndarray:
        """(M, 2) float32 world polyline of a route id."""
        if rid not in self._routes:
            raise DatasetError(os.path.join(self.root, ROUTES), None, f"no route with id {rid!r}")
        return self._routes[rid]

    def shard_file(self, episode: int) -> str:
        return os.path.join(self.root, self.episodes[episode]["file"])

    def num_records(self, episode: int) -> int:
        """The records in an episode's shard file; DatasetError when it cannot be opened."""
        return self._reader(self.shard_file(episode)).num_records()

    def close(self) -> None:
        """Closes the shard files opened so far (they reopen when read again). A corrupt file's
        reader raises its corruption again on closing: that was raised by the read, not here."""
        for reader in self._readers.values():
            try:
                reader.close()
            except RuntimeError:
                continue
        self._readers = {}

    def _reader(self, path: str) -> ArrayRecordReader:
        reader = self._readers.get(path)
        if reader is None:
            if not os.path.exists(path):
                raise DatasetError(path, None, "shard file is missing")
            try:
                reader = ArrayRecordReader(path, "readahead_buffer_size:0")
            except Exception as e:  # noqa: BLE001 -- array_record (C++ via pybind11) raises several kinds on a bad file
                raise DatasetError(path, None, f"cannot open array_record shard: {e}") from None
            self._readers[path] = reader
        return reader

    def read_raw(self, episode: int, steps: Sequence[int]) -> list[bytes]:
        """Record bytes of the given step indices of an episode."""
        e = self.episodes[episode]
        n = e["stop"] - e["start"]
        for s in steps:
            if not 0 <= s < n:
                raise IndexError(f"steps: step {s} outside episode {episode} of length {n}")
        path = self.shard_file(episode)
        reader = self._reader(path)
        indices = [e["start"] + int(s) for s in steps]
        try:
            return reader.read(indices)
        except Exception:  # array_record raises RuntimeError on a corrupt chunk: locate the record
            for index in indices:
                try:
                    reader.read([index])
                except Exception as err:  # noqa: BLE001 -- as above: any failure here marks this record bad
                    raise DatasetError(path, index, f"cannot read record: {err}") from None
            raise

    def read_steps(self, episode: int, steps: Sequence[int], *, decode_images: bool = True) -> list[StepRecord]:
        """Decoded StepRecords of an episode; a malformed record raises DatasetError(file, index)."""
        e = self.episodes[episode]
        path = self.shard_file(episode)
        records = []
        for s, data in zip(steps, self.read_raw(episode, steps)):
            index = e["start"] + int(s)
            try:
                header, step = decode_step(data, decode_images=decode_images)
            except ValueError as err:
                raise DatasetError(path, index, str(err)) from None
            if header != {"episode": e["index"], "step": int(s)}:
                raise DatasetError(path, index, f"record belongs to episode {header['episode']} step "
                                   f"{header['step']}, manifest says episode {e['index']} step {s}")
            records.append(step)
        return records

    def iter_episode(self, episode: int, *, decode_images: bool = True) -> Iterator[StepRecord]:
        yield from self.read_steps(episode, range(self.episode_length(episode)), decode_images=decode_images)


def load_json(path: str, what: str):
    """Parsed JSON of a file; DatasetError naming the file when it is missing or malformed."""
    if not os.path.exists(path):
        raise DatasetError(path, None, f"{what} is missing")
    try:
        with open(path) as f:
            return json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise DatasetError(path, None, f"{what} is not valid JSON: {e}") from None


def _load_manifest(root: str) -> dict:
    path = os.path.join(root, MANIFEST)
    if not os.path.exists(path):
        raise DatasetError(path, None, "manifest is missing: not a dataset, or an incomplete one "
                           "(the manifest is written last)")
    manifest = load_json(path, "manifest")
    if manifest.get("schema_version") != SCHEMA_VERSION:
        old = " (schema 1 labels are one-decision arcs, not timed trajectories: collect it again)" \
            if manifest.get("schema_version") == 1 else ""
        raise DatasetError(path, None, f"schema_version: expected {SCHEMA_VERSION}, "
                           f"got {manifest.get('schema_version')!r}{old}")
    if manifest.get("complete") is not True:
        raise DatasetError(path, None, "dataset is marked incomplete")
    for key in ("episodes", "cameras", "routes_file", "source", "split"):
        if key not in manifest:
            raise DatasetError(path, None, f"manifest lacks the field {key!r}")
    return manifest


def open_dataset(root: str) -> Dataset:
    """Open a complete dataset (manifest present, schema version current) for random access."""
    return Dataset(root)


# ----------------------------------------------------------------------------- validation & stats

@dataclasses.dataclass
class ValidationReport:
    """Outcome of `validate`: counts and the (file, index, problem) of each bad record found."""
    num_episodes: int = 0
    num_records: int = 0
    bad: list = dataclasses.field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.bad


def _check_step(step: StepRecord, info: DatasetInfo, known_routes) -> str | None:
    c = info.cameras[0]
    if np.shape(step.images) != (len(info.cameras), c.height, c.width, 3):
        return f"images: expected {(len(info.cameras), c.height, c.width, 3)}, got {np.shape(step.images)}"
    checks = [("pose", step.pose, (3,)), ("action", step.action, (info.num_waypoints, 3)),
              ("expert_trajectory", step.expert_trajectory, (info.num_waypoints, 3))]
    if step.gnss_pose is not None:
        checks.append(("gnss_pose", step.gnss_pose, (3,)))
    if step.scene is not None:                    # a flat vector of finite numbers (sim.scene's layout)
        checks.append(("scene", step.scene, (np.size(step.scene),)))
    for name, value, shape in checks:
        if np.shape(value) != shape:
            return f"{name}: expected shape {shape}, got {np.shape(value)}"
        if not np.isfinite(value).all():
            return f"{name}: non-finite values"
    if not math.isfinite(step.reward_terms.completion) or not math.isfinite(step.time_s):
        return "reward/time: non-finite values"
    for rid in (step.reference_route_id, step.nav_route_id):
        if rid not in known_routes:
            return f"route id {rid!r} not in the routes file"
    return None


def validate(root: str, *, skip_bad: bool = False) -> ValidationReport:
    """Check a dataset: manifest ↔ shards (files, record counts), every record's fields and shapes.

    Raises DatasetError naming the first bad file/record, or with skip_bad=True collects them all
    in the returned report.
    """
    ds = open_dataset(root)
    report = ValidationReport(num_episodes=ds.num_episodes)
    known = set(ds.route_ids)

    def bad(err: DatasetError):
        if not skip_bad:
            raise err
        report.bad.append((err.path, err.index, err.problem))

    for ep in range(ds.num_episodes):
        path = ds.shard_file(ep)
        e = ds.episodes[ep]
        try:
            n = ds._reader(path).num_records()
        except DatasetError as err:
            bad(err)
            continue
        if n < e["stop"]:
            bad(DatasetError(path, None, f"holds {n} records, manifest expects records "
                                         f"[{e['start']}, {e['stop']})"))
            continue
        for s in range(e["stop"] - e["start"]):
            report.num_records += 1
            try:
                (step,) = ds.read_steps(ep, [s])
            except DatasetError as err:
                bad(err)
                continue
            problem = _check_step(step, ds.info, known)
            if problem is not None:
                bad(DatasetError(path, e["start"] + s, problem))
            if step.done and s != e["stop"] - e["start"] - 1:
                bad(DatasetError(path, e["start"] + s, "done flag set before the episode's last step"))
    return report


def episode_numbers(steps: Iterable[StepRecord]) -> dict[str, np.ndarray]:
    """What the statistics and the driven path need of an episode's T >= 1 steps: ``xy`` (T, 2)
    float32 true positions (metres), ``last_waypoint`` (T, 3) |expert_trajectory| at its last
    waypoint, ``completion`` (T,) float, ``collision`` and ``deviation`` (T,) bool."""
    rows = [(s.pose[:2], np.abs(s.expert_trajectory[-1]), s.reward_terms.completion, s.reward_terms.collision,
             s.reward_terms.deviation) for s in steps]
    xy, last, completion, collision, deviation = zip(*rows)
    return {"xy": np.stack(xy).astype(np.float32), "last_waypoint": np.stack(last),
            "completion": np.array(completion, float), "collision": np.array(collision, bool),
            "deviation": np.array(deviation, bool)}


def dataset_statistics(episodes: Sequence[Mapping[str, np.ndarray]]) -> dict:
    """Dataset statistics of its episodes' ``episode_numbers``: trajectory scales (per-dimension
    99th percentile of |expert_trajectory| at its last waypoint, the scale
    ``models.heads.waypoint_scales`` grows to), episode lengths, reward-term rates."""
    if not episodes:
        return {"num_steps": 0}
    lengths = [len(e["completion"]) for e in episodes]
    every = {key: np.concatenate([e[key] for e in episodes]) for key in episodes[0]}
    scale = np.maximum(np.percentile(every["last_waypoint"], 99, axis=0), 1e-3)
    return {"num_steps": int(sum(lengths)), "trajectory_scale": [float(v) for v in scale],
            "episode_length_mean": float(np.mean(lengths)), "episode_length_max": int(np.max(lengths)),
            "completion_per_step_mean": float(np.mean(every["completion"])),
            "collision_rate": float(np.mean(every["collision"])), "deviation_rate": float(np.mean(every["deviation"]))}


def compute_statistics(ds: Dataset) -> dict:
    """``dataset_statistics`` of a dataset; reads every record's numeric fields (not the images)."""
    return dataset_statistics([episode_numbers(ds.iter_episode(ep, decode_images=False))
                               for ep in range(ds.num_episodes)])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description="Validate an episode dataset (manifest, shards, records).")
    parser.add_argument("root", help="dataset directory")
    parser.add_argument("--skip-bad", action="store_true", help="report every bad record instead of the first")
    args = parser.parse_args(argv)
    try:
        report = validate(args.root, skip_bad=args.skip_bad)
    except DatasetError as err:
        print(f"invalid: {err}")
        return 1
    for path, index, problem in report.bad:
        print(f"bad: {path}{'' if index is None else f'[{index}]'}: {problem}")
    print(f"{report.num_episodes} episodes, {report.num_records} records, {len(report.bad)} bad")
    return 0 if report.ok else 1


if __name__ == "__main__":
    raise SystemExit(main())
