"""VideoQA: clips with a question and a short answer, on disk and as model samples.

Sources: real QA data in the LongVU layout (video files + a JSON list of conversations) via
`load_longvu`, and questions generated from the simulator's privileged state (`generate_sim_videoqa`).
Both are stored as a VideoQA dataset: ``manifest.json`` + ``examples.array_record`` (one record
per example; frames PNG-encoded, serialised with `episodes.pack` — no pickle).
"""
from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import re
import shutil
import tempfile
from typing import Iterable, Sequence

import numpy as np
from array_record.python.array_record_module import ArrayRecordReader

from urbanvla_jax import geometry
from urbanvla_jax.data import collect, video
from urbanvla_jax.data import episodes as E
from urbanvla_jax.file_modes import umask
from urbanvla_jax.policy.transforms import pad_tokens, resize_images
from urbanvla_jax.route import corners as corners_lib
from urbanvla_jax.text import chat

KIND = "videoqa"
# The VideoQA dataset layout (its own: the episodes' schema covers trajectories, which it has none of).
SCHEMA_VERSION = 1
EXAMPLES = "examples.array_record"
_IMAGE_PLACEHOLDER = re.compile(r"\s*<(image|video)>\s*")


@dataclasses.dataclass(frozen=True)
class VideoQAExample:
    """One question about a clip.

    frames: (T, H, W, 3) uint8, oldest first.
    frame_time: (T,) float32 seconds relative to the newest frame (<= 0, last is 0).
    """
    frames: np.ndarray
    frame_time: np.ndarray
    question: str
    answer: str
    category: str = ""
    id: str = ""


# ----------------------------------------------------------------------------- LongVU layout

def _turns(conversations) -> list[tuple[str, str]]:
    """(question, answer) pairs from a LongVU/LLaVA conversation list (human/gpt alternating)."""
    if not isinstance(conversations, list):
        raise ValueError(f"'conversations': expected a list of {{'from', 'value'}} turns, "
                         f"got {type(conversations).__name__}")
    pairs, question = [], None
    for k, turn in enumerate(conversations):
        if not isinstance(turn, dict):
            raise ValueError(f"'conversations'[{k}]: expected a {{'from', 'value'}} turn, "
                             f"got {type(turn).__name__}")
        role, value = turn.get("from"), turn.get("value")
        if not isinstance(value, str):
            raise ValueError(f"'conversations'[{k}] lacks a string 'value'")
        if role in ("human", "user"):
            question = _IMAGE_PLACEHOLDER.sub(" ", value).strip()
        elif role in ("gpt", "assistant") and question is not None:
            pairs.append((question, value.strip()))
            question = None
    if not pairs:
        raise ValueError("'conversations': no (human, gpt) question/answer pair")
    return pairs


def load_longvu(annotation_path: str, video_root: str, *, fps: float = 1.0, max_frames: int = 16,
                image_size: tuple[int, int] = (64, 64), skip_bad: bool = False
                ) -> tuple[list[VideoQAExample], int]:
    """Read a LongVU-style annotation file into examples.

    The file is a JSON list of ``{"id", "video": <path relative to video_root>, "conversations":
    [{"from": "human", "value": "<image>\\nquestion"}, {"from": "gpt", "value": "answer"}, ...]}``;
    each human/gpt pair becomes one example. Frames are read with opencv at `fps` (at most
    `max_frames`, uniformly spread) and resized to `image_size` (H, W).
    Returns (examples, number of entries skipped). Without `skip_bad` a bad entry (missing or
    unreadable video, malformed conversation) raises DatasetError naming the file and entry index.
    """
    entries = E.load_json(annotation_path, "annotation file")
    if not isinstance(entries, list):
        raise E.DatasetError(annotation_path, None, f"expected a JSON list, got {type(entries).__name__}")
    examples, skipped = [], 0
    for i, entry in enumerate(entries):
        try:
            if not isinstance(entry, dict) or "video" not in entry or "conversations" not in entry:
                raise ValueError("entry lacks 'video' or 'conversations'")
            if not isinstance(entry["video"], str) or not entry["video"]:
                raise ValueError(f"'video': expected a video path relative to {video_root}, "
                                 f"got {entry['video']!r}")
            pairs = _turns(entry["conversations"])
            path = os.path.join(video_root, entry["video"])
            frames, times = video.read_at_fps(path, fps, max_frames=max_frames, size=image_size)
        except (ValueError, E.DatasetError) as err:
            if skip_bad:
                skipped += 1
                continue
            if isinstance(err, E.DatasetError):
                raise E.DatasetError(annotation_path, i, f"video {err.path}: {err.problem}") from None
            raise E.DatasetError(annotation_path, i, str(err)) from None
        rel = (times - times[-1]).astype(np.float32)
        for k, (q, a) in enumerate(pairs):
            examples.append(VideoQAExample(frames, rel, q, a, category=str(entry.get("category", "")),
                                           id=f"{entry.get('id', i)}/{k}"))
    return examples, skipped


# ----------------------------------------------------------------------------- simulator questions

ROAD_CLASSES = (0, 5)          # world.Semantic ROAD, LANE_MARKING
CROSSWALK_CLASS = 2            # world.Semantic CROSSWALK
PEDESTRIAN_ANSWERS = ("none", "one", "two", "three or more")


@dataclasses.dataclass(frozen=True)
class SceneState:
    """Privileged state at a clip's newest frame (numpy; world-frame metres, radians).

    semantic (Hr, Wr) world.Semantic raster, cell (i, j) covering x in origin[0] + j*res, y in
    origin[1] + i*res; object_xy (K, 2), object_radius (K,) bounding radius, object_valid (K,);
    pose (3,); ped_xy (P, 2), ped_valid (P,); reference_route (M, 2).
    """
    semantic: np.ndarray
    origin: np.ndarray
    resolution: float
    object_xy: np.ndarray
    object_radius: np.ndarray
    object_valid: np.ndarray
    pose: np.ndarray
    ped_xy: np.ndarray
    ped_valid: np.ndarray
    reference_route: np.ndarray


def _cell(scene: SceneState, xy: np.ndarray) -> int | None:
    j, i = np.floor((np.asarray(xy) - scene.origin) / scene.resolution).astype(int)
    h, w = scene.semantic.shape
    return int(scene.semantic[i, j]) if 0 <= i < h and 0 <= j < w else None


def pedestrians_ahead(scene: SceneState, *, range_m: float = 10.0, half_width_m: float = 3.0) -> str:
    """How many pedestrians are within `range_m` ahead and `half_width_m` to either side."""
    ego = geometry.world_to_ego_points(scene.ped_xy[scene.ped_valid], scene.pose)
    count = int(np.sum((ego[:, 0] > 0) & (ego[:, 0] <= range_m) & (np.abs(ego[:, 1]) <= half_width_m)))
    return PEDESTRIAN_ANSWERS[min(count, 3)]


def on_crosswalk(scene: SceneState) -> str:
    return "yes" if _cell(scene, scene.pose[:2]) == CROSSWALK_CLASS else "no"


def road_side(scene: SceneState, *, radius_m: float = 12.0) -> str | None:
    """Side ("left"/"right") of the nearest road cell within `radius_m`; None when there is none."""
    r = int(np.ceil(radius_m / scene.resolution))
    j0, i0 = np.floor((scene.pose[:2] - scene.origin) / scene.resolution).astype(int)
    h, w = scene.semantic.shape
    i_lo, i_hi, j_lo, j_hi = max(i0 - r, 0), min(i0 + r + 1, h), max(j0 - r, 0), min(j0 + r + 1, w)
    window = scene.semantic[i_lo:i_hi, j_lo:j_hi]
    ii, jj = np.nonzero(np.isin(window, ROAD_CLASSES))
    if not len(ii):
        return None
    centres = scene.origin + (np.stack([jj + j_lo, ii + i_lo], -1) + 0.5) * scene.resolution
    ego = geometry.world_to_ego_points(centres, scene.pose)
    dist = np.hypot(ego[:, 0], ego[:, 1])
    if dist.min() > radius_m:
        return None
    return "left" if ego[np.argmin(dist), 1] > 0 else "right"


def obstacle_ahead(scene: SceneState, *, range_m: float = 6.0, half_width_m: float = 0.75) -> str:
    """Is a static object's footprint within the agent's path (width 2·half_width_m) ahead?"""
    ego = geometry.world_to_ego_points(scene.object_xy[scene.object_valid], scene.pose)
    radius = scene.object_radius[scene.object_valid]
    hit = (ego[:, 0] > 0) & (ego[:, 0] <= range_m) & (np.abs(ego[:, 1]) <= half_width_m + radius)
    return "yes" if hit.any() else "no"


def sidewalk_turn(scene: SceneState, *, range_m: float = 25.0) -> str:
    """Direction of the reference route's first corner within `range_m` ahead ("straight": none)."""
    route = geometry.check_polyline(scene.reference_route, "reference_route")
    arc = geometry.arc_length(route)
    here = float(geometry.project(route, scene.pose[:2], arc).arc_m)
    found = corners_lib.detect_route_corners(route)
    ahead = (found.arc_m > here) & (found.arc_m <= here + range_m)
    if not ahead.any():
        return "straight"
    return "left" if found.angle_rad[np.flatnonzero(ahead)[0]] > 0 else "right"


def path_side(scene: SceneState, *, free_m: float = 1.0) -> str:
    """Side of the walking path (the reference route, centred on the sidewalk): "left" / "right"
    when its closest point is more than `free_m` to that side of the agent, else "here"."""
    route = geometry.check_polyline(scene.reference_route, "reference_route")
    closest = geometry.project(route, scene.pose[:2]).closest
    lateral = float(geometry.world_to_ego_points(closest[None], scene.pose)[0, 1])
    if abs(lateral) <= free_m:
        return "here"
    return "left" if lateral > 0 else "right"


QUESTIONS = {
    "pedestrians": ("How many pedestrians are ahead within 10 meters?", pedestrians_ahead),
    "crosswalk": ("Is the agent on a crosswalk?", on_crosswalk),
    "road_side": ("Which side is the road on?", road_side),
    "obstacle": ("Is there an obstacle in the path ahead?", obstacle_ahead),
    "sidewalk_turn": ("Which way does the sidewalk turn ahead?", sidewalk_turn),
    "path_side": ("Where is the walking path: left, right or here?", path_side),
}


def scene_questions(scene: SceneState, categories: Sequence[str] = tuple(QUESTIONS)) -> list[tuple[str, str, str]]:
    """(category, question, answer) for each category that has an answer in this scene."""
    out = []
    for category in categories:
        question, answer_fn = QUESTIONS[category]
        answer = answer_fn(scene)
        if answer is not None:
            out.append((category, question, answer))
    return out


def balance(examples: Sequence[VideoQAExample], rng: np.random.Generator) -> list[VideoQAExample]:
    """Subsample each category to equal counts per answer (the rarest answer's count); categories
    with a single answer value are dropped, since they carry no information."""
    by_answer: dict = collections.defaultdict(lambda: collections.defaultdict(list))
    for i, ex in enumerate(examples):
        by_answer[ex.category][ex.answer].append(i)
    keep = []
    for answers in by_answer.values():
        if len(answers) < 2:
            continue
        n = min(len(v) for v in answers.values())
        for indices in answers.values():
            keep.extend(rng.choice(indices, n, replace=False).tolist())
    return [examples[i] for i in sorted(keep)]


def scene_state(world, pose, ped_xy, ped_valid, reference_route) -> SceneState:
    """SceneState from a simulator world (world.World, numpy) and the privileged state."""
    size = np.asarray(world.object_size, np.float64)
    radius = np.where(np.asarray(world.object_shape) == 1, np.hypot(size[:, 0], size[:, 1]), size[:, 0])
    return SceneState(semantic=np.asarray(world.semantic), origin=np.asarray(world.origin, np.float64),
                      resolution=float(world.resolution), object_xy=np.asarray(world.object_xy, np.float64),
                      object_radius=radius, object_valid=np.asarray(world.object_valid, bool),
                      pose=np.asarray(pose, np.float64), ped_xy=np.asarray(ped_xy, np.float64),
                      ped_valid=np.asarray(ped_valid, bool), reference_route=np.asarray(reference_route))


def generate_sim_videoqa(config: collect.CollectConfig, *, num_frames: int = 4, every: int = 3,
                         balanced: bool = True) -> list[VideoQAExample]:
    """VideoQA examples from expert rollouts: at every `every`-th step (from num_frames - 1 on), the
    front-camera clip of the last `num_frames` steps and one question per category answered from
    the privileged state at the newest frame; balanced per category when `balanced`."""
    examples = []
    for group in collect.groups(config):
        for episode in collect.rollout_group(config, group, privileged=True, labelled=False):
            reference = episode["routes"][E.route_id(episode["index"], "reference")]
            steps = episode["steps"]
            for t in range(num_frames - 1, len(steps), every):
                clip = steps[t - num_frames + 1:t + 1]
                frames = np.stack([s.images[0] for s in clip])
                times = np.array([s.time_s - clip[-1].time_s for s in clip], np.float32)
                ped_xy, ped_valid = episode["pedestrians"][t]
                scene = scene_state(episode["world"], steps[t].pose, ped_xy, ped_valid, reference)
                for category, question, answer in scene_questions(scene):
                    examples.append(VideoQAExample(frames, times, question, answer, category,
                                                   f"{episode['index']:06d}/{t}/{category}"))
    if balanced:
        examples = balance(examples, np.random.default_rng([config.seed, 11]))
    return examples


def cached_sim_videoqa(config: collect.CollectConfig, cache_dir: str, *, num_frames: int = 4,
                       every: int = 3) -> str:
    """The simulator VideoQA dataset for `config` under cache_dir (generated when its manifest is
    missing; a folder there without one is replaced)."""
    root = os.path.join(os.path.expanduser(cache_dir), f"videoqa_{collect.cache_key(config)}_{num_frames}f{every}")
    if not os.path.exists(os.path.join(root, E.MANIFEST)):
        examples = generate_sim_videoqa(config, num_frames=num_frames, every=every)
        write_videoqa(root, examples, source="sim", attributes={"collect": dataclasses.asdict(config)},
                      overwrite=True)
    return root


# ----------------------------------------------------------------------------- storage

def _encode(ex: VideoQAExample) -> bytes:
    frames = np.asarray(ex.frames)
    if frames.ndim != 4 or frames.shape[-1] != 3 or frames.dtype != np.uint8 or not len(frames):
        raise ValueError(f"frames: expected (T >= 1, H, W, 3) uint8, got {frames.shape} {frames.dtype}")
    if np.shape(ex.frame_time) != (len(frames),):
        raise ValueError(f"frame_time: expected shape ({len(frames)},), got {np.shape(ex.frame_time)}")
    return E.pack({"frames": [E.encode_image(f, "png") for f in frames],
                   "frame_time": np.asarray(ex.frame_time, np.float32), "question": ex.question,
                   "answer": ex.answer, "category": ex.category, "id": ex.id})


def answer_distribution(examples: Iterable[VideoQAExample]) -> dict[str, dict[str, int]]:
    """{category: {answer: count}} over examples."""
    dist: dict = collections.defaultdict(collections.Counter)
    for ex in examples:
        dist[ex.category][ex.answer] += 1
    return {c: dict(sorted(v.items())) for c, v in sorted(dist.items())}


def _contents(root: str) -> str:
    """What a non-empty folder holds, in words, for an error message."""
    manifest = os.path.join(root, E.MANIFEST)
    if os.path.isfile(manifest):
        try:
            kind = E.load_json(manifest, "manifest")
        except E.DatasetError:
            return "holds an unreadable manifest.json"
        if isinstance(kind, dict) and kind.get("kind") == KIND:
            return "holds a VideoQA dataset"
        if isinstance(kind, dict) and "episodes" in kind:
            return "holds a navigation dataset"
        return "holds a manifest.json of no dataset of this project"
    if os.path.isfile(os.path.join(root, collect.SETTINGS)) or os.path.isdir(os.path.join(root, E.SHARDS)):
        return "holds a navigation dataset (or a collection of one)"
    return "is not empty and holds no dataset of this project"


def check_out(root: str, *, overwrite: bool = False) -> str:
    """The absolute path of ``root`` when a VideoQA dataset may be written there: a new path, an
    empty folder, or with ``overwrite`` a folder holding anything (replaced once the new dataset
    is complete). Otherwise a ``ValueError`` naming ``out`` and what the folder holds; a file
    there is refused even with ``overwrite``."""
    root = os.path.abspath(os.path.expanduser(root))
    if os.path.exists(root) and not os.path.isdir(root):
        raise ValueError(f"out: {root} is a file, expected a folder for the VideoQA dataset; use a new --out")
    if os.path.isdir(root) and os.listdir(root) and not overwrite:
        raise ValueError(f"out: {root} {_contents(root)}; use a new --out, or --overwrite to replace it "
                         "(once the new dataset is complete)")
    return root


def _move_into_place(staging: str, root: str) -> None:
    """Renames the finished folder ``staging`` to ``root``, replacing what ``root`` holds."""
    if os.path.isdir(root) and os.listdir(root):
        replaced = tempfile.mkdtemp(prefix=f".{os.path.basename(root)}.replaced-", dir=os.path.dirname(root))
        os.rmdir(replaced)
        os.replace(root, replaced)
        try:
            os.replace(staging, root)
        except BaseException:
            os.replace(replaced, root)
            raise
        shutil.rmtree(replaced)
        return
    if os.path.isdir(root):
        os.rmdir(root)
    os.replace(staging, root)


def write_videoqa(root: str, examples: Sequence[VideoQAExample], *, source: str,
                  attributes: dict | None = None, overwrite: bool = False) -> dict:
    """Write a VideoQA dataset at ``root``: built in a sibling folder (records, then the manifest)
    and renamed into place when complete, so ``root`` holds either the whole dataset or what it
    held before. ``root`` must be new or empty unless ``overwrite`` (``check_out``)."""
    root = check_out(root, overwrite=overwrite)
    parent = os.path.dirname(root)
    os.makedirs(parent, exist_ok=True)
    staging = tempfile.mkdtemp(prefix=f".{os.path.basename(root)}.partial-", dir=parent)
    try:
        E.atomic_write_records(os.path.join(staging, EXAMPLES), (_encode(ex) for ex in examples))
        shapes = sorted({tuple(np.shape(ex.frames)[1:3]) for ex in examples})
        manifest = {"schema_version": SCHEMA_VERSION, "kind": KIND, "complete": True, "source": source,
                    "num_examples": len(examples), "image_sizes": [list(s) for s in shapes],
                    "max_frames": max((len(ex.frames) for ex in examples), default=0),
                    "answer_distribution": answer_distribution(examples), "attributes": dict(attributes or {})}
        E.atomic_write_json(os.path.join(staging, E.MANIFEST), manifest)
        os.chmod(staging, 0o777 & ~umask())
        _move_into_place(staging, root)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return manifest


class VideoQADataset:
    """Random access to a VideoQA dataset's examples (picklable; the reader reopens lazily)."""

    def __init__(self, root: str):
        self.root = str(root)
        path = os.path.join(self.root, E.MANIFEST)
        if not os.path.exists(path):
            raise E.DatasetError(path, None, "manifest is missing: not a VideoQA dataset, or an incomplete one")
        self.manifest = E.load_json(path, "manifest")
        if self.manifest.get("kind") != KIND or self.manifest.get("schema_version") != SCHEMA_VERSION:
            raise E.DatasetError(path, None, f"expected kind {KIND!r} schema {SCHEMA_VERSION}, got kind "
                                 f"{self.manifest.get('kind')!r} schema {self.manifest.get('schema_version')!r}")
        self._reader = None

    def __getstate__(self):
        return {**self.__dict__, "_reader": None}

    def __len__(self) -> int:
        return int(self.manifest["num_examples"])

    def __getitem__(self, index: int) -> VideoQAExample:
        path = os.path.join(self.root, EXAMPLES)
        if self._reader is None:
            if not os.path.exists(path):
                raise E.DatasetError(path, None, "examples file is missing")
            self._reader = ArrayRecordReader(path, "readahead_buffer_size:0")
            if self._reader.num_records() != len(self):
                raise E.DatasetError(path, None, f"holds {self._reader.num_records()} records, "
                                     f"manifest says {len(self)}")
        try:
            (data,) = self._reader.read([int(index)])
            obj = E.unpack(data)
            frames = np.stack([E.decode_image(b) for b in obj["frames"]])
            return VideoQAExample(frames, obj["frame_time"], obj["question"], obj["answer"],
                                  obj["category"], obj["id"])
        except (ValueError, KeyError, RuntimeError) as err:
            raise E.DatasetError(path, int(index), f"bad example record: {err}") from None


def validate_videoqa(root: str) -> int:
    """Reads and decodes every example of a VideoQA dataset (as ``data.episodes.validate`` does
    for navigation data), so that a bad record is an error naming it before training, not at
    the step that draws it. Returns the number of examples."""
    dataset = VideoQADataset(root)
    for index in range(len(dataset)):
        example = dataset[index]
        if not (len(example.frames) and np.shape(example.frame_time) == (len(example.frames),)):
            raise E.DatasetError(os.path.join(root, EXAMPLES), index, "frames and frame_time do not match")
    return len(dataset)


# ----------------------------------------------------------------------------- samples

def prompt_text(question: str) -> str:
    """The VideoQA prompt the model sees before the answer (without a chat format)."""
    return f"Question: {question}\nAnswer:"


def prompt_and_answer(question: str, answer: str, chat_format: str = "none") -> tuple[str, str]:
    """(prompt, answer) texts: ``Question: ...\nAnswer:`` and `` answer`` as plain text, or the
    question as the user's turn and the answer as the assistant's in a chat format."""
    if chat_format == "none":
        return prompt_text(question), " " + answer
    return question + chat.get(chat_format).suffix, answer


def make_videoqa_sample(example: VideoQAExample, tokenizer, *, num_frames: int, max_tokens: int,
                        image_size: tuple[int, int], chat_format: str = "none") -> dict:
    """One VideoQA model sample (the contract's keys, no batch dim; C = 1 front camera).

    images (T, 1, H, W, 3) uint8 (left-padded, uniformly subsampled past T), frame_mask (T,),
    frame_time (T,) float32 s, azimuth (1,), camera_mask (1,), tokens/token_mask/loss_mask (L,)
    with loss_mask True on the answer tokens and the closing eos.
    """
    frames, times = np.asarray(example.frames), np.asarray(example.frame_time, np.float32)
    if len(frames) > num_frames:
        keep = np.round(np.linspace(0, len(frames) - 1, num_frames)).astype(int)
        frames, times = frames[keep], times[keep]
    frames = resize_images(frames, tuple(image_size))
    pad = num_frames - len(frames)
    images = np.zeros((num_frames, 1, *image_size, 3), np.uint8)
    images[pad:, 0] = frames
    frame_time = np.zeros((num_frames,), np.float32)
    frame_time[pad:] = times
    frame_mask = np.arange(num_frames) >= pad

    prompt_str, answer_str = prompt_and_answer(example.question, example.answer, chat_format)
    prompt = tokenizer.encode(prompt_str)
    answer = tokenizer.encode(answer_str) + [tokenizer.eos_id]
    ids = (prompt + answer)[:max_tokens]
    if len(prompt) >= max_tokens:
        raise ValueError(f"max_tokens: prompt of example {example.id!r} needs {len(prompt) + 1} tokens, "
                         f"got {max_tokens}")
    tokens, token_mask = pad_tokens(ids, max_tokens, tokenizer.pad_id)
    loss_mask = token_mask & (np.arange(max_tokens) >= len(prompt))
    return {"images": images, "frame_mask": frame_mask, "frame_time": frame_time,
            "azimuth": np.zeros((1,), np.float32), "camera_mask": np.ones((1,), bool),
            "tokens": tokens, "token_mask": token_mask, "loss_mask": loss_mask}


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        description="Build a VideoQA dataset: generated in the simulator (privileged-state answers) or "
                    "converted from LongVU-layout annotations (--longvu).")
    parser.add_argument("--out", required=True)
    parser.add_argument("--frames", type=int, default=4, help="frames per clip (simulator)")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--task", choices=("pointnav", "socialnav"), default="socialnav")
    parser.add_argument("--split", default="train")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--every", type=int, default=3, help="steps between questioned frames")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--longvu", default="", help="LongVU annotation JSON to convert instead")
    parser.add_argument("--video-root", default="", help="directory the annotation's video paths are relative to")
    parser.add_argument("--fps", type=float, default=1.0, help="frame rate read from LongVU videos")
    parser.add_argument("--max-frames", type=int, default=16)
    parser.add_argument("--skip-bad", action="store_true", help="drop and count unusable LongVU entries")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a non-empty --out once the new dataset is complete")
    args = parser.parse_args(argv)
    try:
        out = check_out(args.out, overwrite=args.overwrite)
    except ValueError as e:
        parser.error(str(e))
    size = (args.image_size, args.image_size)
    if args.longvu:
        examples, skipped = load_longvu(args.longvu, args.video_root or os.path.dirname(args.longvu), fps=args.fps,
                                        max_frames=args.max_frames, image_size=size, skip_bad=args.skip_bad)
        if not examples:
            raise SystemExit(f"error: --longvu: no example in {args.longvu} ({skipped} entries skipped); "
                             f"{out} is left as it was")
        manifest = write_videoqa(out, examples, source="web", attributes={"longvu": args.longvu, "skipped": skipped},
                                 overwrite=args.overwrite)
    else:
        config = collect.CollectConfig(task=args.task, split=args.split, episodes=args.episodes, out=out,
                                       seed=args.seed, image_size=args.image_size)
        examples = generate_sim_videoqa(config, num_frames=args.frames, every=args.every)
        manifest = write_videoqa(out, examples, source="sim", attributes={"collect": dataclasses.asdict(config)},
                                 overwrite=args.overwrite)
    print(json.dumps({"examples": manifest["num_examples"], "answer_distribution": manifest["answer_distribution"]},
                     indent=1))


if __name__ == "__main__":
    main()
