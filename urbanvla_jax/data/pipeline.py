"""grain input pipelines: navigation (SFT), IQL transitions and VideoQA samples as numpy batches.

Navigation pipeline, per dataset: a random-access source of (episode, step) indices -> shuffle
(a new permutation each epoch) -> repeat -> random_map(sample; fresh randomness each epoch);
datasets mixed with weights (grain mix) -> this JAX process's shard -> threaded prefetch ->
batch. The iterator is a grain `DatasetIterator`: `get_state()` / `set_state()` (or orbax via
`grain.checkpoint`) restore it exactly.

A navigation sample at step t of an episode (no batch dim): the model inputs of the config's
`InputSpec` (`inputs.model_keys`), built by `policy.transforms.model_inputs`, the function a
deployed policy builds its inputs with, and its label:
  images (T, C, H, W, 3) uint8   frames t-(T-1)s .. t (s = frame_stride); frames before the
                                 episode start are zeros and masked; cameras beyond the dataset's
                                 are zeros and masked
  frame_mask (T,) bool, frame_time (T,) float32 seconds relative to the newest frame
  azimuth (C,) float32 radians, camera_mask (C,) bool
  tokens (L,) int32 / token_mask (L,) bool: the roadbook instruction, right-padded with pad_id
  roadbook (R, 2) float32: the roadbook's egocentric waypoints, metres (R = horizon / step),
                          when `inputs.roadbook_token`
  scene (F,) float32: the step's stored scene features / inputs.scene_scale, when the spec has them
  walkway (F,) float32 / walkway_mask () bool: with `walkway_targets`, the step's walkway fields
                          (``walkway_target``), the auxiliary head's target
  trajectory (N, 3) float32: the expert's timed trajectory (egocentric poses 1..N decisions
                             ahead) / transforms.waypoint_scales
The route of the roadbook is, with probability `htl_probability`, an HTL-lifted route of the
episode's whole ground-truth route (the expert's reference route in simulator data, the recorded
trajectory in web video): one of `htl_routes` routes lifted once per episode, so that, as a
nav-app route, it is fixed for the episode and keeps its turns up to the corner (falling back to
the nav-app route when HTL rejects the ground truth); else the episode's nav-app route. The
roadbook is made at the GNSS pose when the dataset has one (what the deployed policy sees), else
the true pose.
IQL samples add `action` (N, 3) normalised likewise, `reward` () float32 =
λc·Δcompletion − λcol·collision − λdev·deviation (λ from the manifest unless configured),
`done` () bool, and `next_<key>` for each model input at step t + 1 with the same route (at a
terminal step, s' repeats s and done masks it; the last step of a truncated episode is dropped).
A recorded drive's steps taken over by the operator are dropped, and in SFT its safety stops too
(``NavigationSampler.unlabelled``).
"""
from __future__ import annotations

import dataclasses
import logging
from collections.abc import Mapping, Sequence

import grain
import jax
import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import videoqa as vqa
from urbanvla_jax.policy.transforms import (
    InputSpec,
    frame_times,
    model_inputs,
    nominal_frame_times,
    waypoint_scales,
    window_steps,
)
from urbanvla_jax.route import htl
from urbanvla_jax.route.roadbook import turns_from_corners
from urbanvla_jax.sim import scene as scene_lib
from urbanvla_jax.sim import walkway as walkway_lib
from urbanvla_jax.text.tokenizer import Tokenizer

MODES = ("sft", "iql")


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Input pipeline settings (embed in a training config as a dict: `PipelineConfig(**d)`).

    inputs: the ``InputSpec`` the samples are built with (frames, image size, cameras, tokens,
      roadbook, waypoints, trajectory scale, chat format); a dict (from JSON) is read with
      ``InputSpec.from_dict``. Its ``azimuths`` and ``decision_dt_s`` are a deployed robot's; a
      sample takes them from its dataset.
    datasets: ((directory, weight), ...) navigation datasets mixed with these weights.
    videoqa_datasets: ((directory, weight), ...) VideoQA datasets; with videoqa_batch_size > 0 the
      SFT pipeline yields {"navigation": batch, "videoqa": batch}.
    batch_size / videoqa_batch_size: global batch sizes (split evenly over JAX processes).
    videoqa_max_tokens: L of the VideoQA prompt+answer tokens.
    walkway_targets: navigation samples carry their step's walkway fields as the auxiliary head's
      target (``walkway`` (F,) float32 scaled by ``sim.scene.SCALE``, ``walkway_mask`` () bool: the
      step has scene features; zeros and False where it has none).
    htl_probability: chance of an HTL-lifted route instead of the nav-app route.
    htl_routes: HTL routes lifted per episode (each once, seeded by `seed`, the episode and
      its number); a sample picks one of them at random.
    roadbook_shift_m: radius (metres) of a random world-frame translation of each sample's
      roadbook route, uniform over the disc (a map-misregistration augmentation: the route's
      lateral offset from the agent stops telling where the sidewalk is); 0 = none.
    reward_weights: (completion, collision, deviation) λ; () = each dataset's manifest.
    tokenizer_json: the text of a tokenizer.json (the run's); "" = the bundled default.
    num_epochs: passes over the data; 0 = repeat forever.
    read_threads / prefetch_buffer: grain ReadOptions for the per-sample work.
    skip_bad: drop (and count) samples whose records are bad instead of raising.
    """
    inputs: InputSpec | None = None
    datasets: tuple = ()
    videoqa_datasets: tuple = ()
    mode: str = "sft"
    batch_size: int = 8
    videoqa_batch_size: int = 0
    videoqa_max_tokens: int = 48
    walkway_targets: bool = False
    htl_probability: float = 0.5
    htl_routes: int = 4
    roadbook_shift_m: float = 0.0
    reward_weights: tuple = ()
    tokenizer_json: str = ""
    seed: int = 0
    shuffle: bool = True
    num_epochs: int = 0
    read_threads: int = 2
    prefetch_buffer: int = 16
    skip_bad: bool = False

    def __post_init__(self):
        if isinstance(self.inputs, Mapping):
            object.__setattr__(self, "inputs", InputSpec.from_dict(self.inputs))
        # Configs reloaded from JSON hold lists: normalise to tuples (hashable, comparable).
        for name in ("datasets", "videoqa_datasets"):
            entries = getattr(self, name)
            if any(isinstance(e, str) or len(e) != 2 for e in entries):
                raise ValueError(f"{name}: expected (directory, weight) pairs, got {entries!r}")
            object.__setattr__(self, name, tuple((str(p), float(w)) for p, w in entries))
        object.__setattr__(self, "reward_weights", tuple(self.reward_weights))
        if self.mode not in MODES:
            raise ValueError(f"mode: expected one of {MODES}, got {self.mode!r}")
        if not self.datasets and not self.videoqa_datasets:
            raise ValueError("datasets: expected at least one (directory, weight) pair, got none")
        if not isinstance(self.inputs, InputSpec):
            raise ValueError(f"inputs: expected the policy's InputSpec (or its dict), got {self.inputs!r}")
        for name in ("datasets", "videoqa_datasets"):
            for entry in getattr(self, name):
                if not entry[1] > 0:
                    raise ValueError(f"{name}: expected (directory, weight > 0) pairs, got {entry!r}")
        for name in ("batch_size", "htl_routes", "videoqa_max_tokens"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name}: expected >= 1, got {getattr(self, name)}")
        if self.reward_weights and len(self.reward_weights) != 3:
            raise ValueError(f"reward_weights: expected (completion, collision, deviation) or (), "
                             f"got {self.reward_weights}")
        if not 0.0 <= self.htl_probability <= 1.0:
            raise ValueError(f"htl_probability: expected in [0, 1], got {self.htl_probability}")
        if not self.roadbook_shift_m >= 0.0:
            raise ValueError(f"roadbook_shift_m: expected >= 0 metres, got {self.roadbook_shift_m}")
        if self.videoqa_batch_size and not self.videoqa_datasets:
            raise ValueError("videoqa_batch_size: > 0 needs videoqa_datasets")


# ----------------------------------------------------------------------------- rewards

def reward(terms: E.RewardTerms, weights: Sequence[float]) -> float:
    """r = λc·Δcompletion − λcol·collision − λdev·deviation."""
    return float(weights[0] * terms.completion - weights[1] * terms.collision - weights[2] * terms.deviation)


# ----------------------------------------------------------------------------- navigation samples

class NavigationSampler:
    """Builds navigation / IQL samples from one episode dataset (picklable for grain workers)."""

    def __init__(self, dataset: E.Dataset, config: PipelineConfig, tokenizer: Tokenizer):
        self.ds, self.config, self.tokenizer = dataset, config, tokenizer
        spec = config.inputs
        self.scale = waypoint_scales(spec.trajectory_scale, spec.num_waypoints)
        info = dataset.info
        if info.num_waypoints != spec.num_waypoints:
            raise ValueError(f"num_waypoints: dataset {dataset.root} stores {info.num_waypoints}, "
                             f"config wants {spec.num_waypoints}")
        if abs(info.decision_dt_s - spec.decision_dt_s) > 1e-9:
            raise ValueError(f"decision_dt_s: dataset {dataset.root} steps {info.decision_dt_s} s apart, the policy's "
                             f"timed trajectories {spec.decision_dt_s} s (its labels would mean other times)")
        if len(info.cameras) > spec.num_cameras:
            raise ValueError(f"num_cameras: dataset {dataset.root} has {len(info.cameras)} cameras, "
                             f"config allows {spec.num_cameras}")
        self.weights = tuple(config.reward_weights) or tuple(
            info.reward_weights[k] for k in ("completion", "collision", "deviation"))
        self.azimuths = tuple(c.azimuth for c in info.cameras)
        lengths = np.array([dataset.episode_length(e) for e in range(dataset.num_episodes)])
        self.offsets = np.concatenate([[0], np.cumsum(lengths)])
        self.skipped = 0
        self._lifted: dict[tuple, np.ndarray | None] = {}
        self._route_turns: dict[tuple, list] = {}

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """Flat sample index -> (episode, step)."""
        episode = int(np.searchsorted(self.offsets, index, side="right") - 1)
        return episode, int(index - self.offsets[episode])

    def lifted_route(self, episode: int, variant: int) -> np.ndarray | None:
        """HTL route number `variant` of an episode's ground-truth route, (K, 2) float32 world metres,
        or None when HTL rejects it; lifted once (seeded by the config's seed, episode, variant)."""
        key = (episode, variant)
        if key not in self._lifted:
            e = self.ds.episodes[episode]["index"]
            truth = self.ds.route(E.route_id(e, "reference"))
            sim = self.ds.info.source == "sim"
            rng = np.random.default_rng([self.config.seed, e, variant, 13])
            try:
                # A simulator route is an exact polyline, not GNSS samples: densify it so that
                # HTL's jump filter judges samples, as on a recorded trajectory.
                if sim:
                    truth = geometry.resample(truth, htl.HTLConfig().step_m)
                lifted = htl.lift_route(truth, rng, source="sim" if sim else "web")
            except ValueError:  # a degenerate ground truth (fewer than two distinct points)
                lifted = None
            self._lifted[key] = None if lifted is None else np.asarray(lifted, np.float32)
        return self._lifted[key]

    def choose_route(self, episode: int, rng: np.random.Generator) -> tuple[np.ndarray, tuple]:
        """The world route of this sample's roadbook and its key: ("htl", episode, variant) or
        ("nav", episode)."""
        e = self.ds.episodes[episode]["index"]
        if rng.random() < self.config.htl_probability:
            variant = int(rng.integers(self.config.htl_routes))
            lifted = self.lifted_route(episode, variant)
            if lifted is not None:
                return lifted, ("htl", episode, variant)
        return self.ds.route(E.route_id(e, "nav")), ("nav", episode)

    def shift_route(self, route_xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """route_xy (M, 2) world metres translated uniformly within `roadbook_shift_m` (a copy)."""
        radius = self.config.roadbook_shift_m
        if radius == 0.0:
            return route_xy
        r, angle = radius * np.sqrt(rng.random()), rng.uniform(0.0, 2.0 * np.pi)
        return (route_xy + r * np.array([np.cos(angle), np.sin(angle)])).astype(route_xy.dtype)

    def _turns(self, key: tuple, route_xy: np.ndarray) -> list:
        """Corner-detected turns of a route (by `choose_route`'s key), cached: every step of an
        episode shares its routes."""
        if key not in self._route_turns:
            self._route_turns[key] = turns_from_corners(route_xy)
        return self._route_turns[key]

    def _state(self, episode: int, step: int, route_xy: np.ndarray, turns: list) -> tuple[dict, E.StepRecord]:
        """The model inputs at (episode, step) with the roadbook of ``route_xy``, and its record."""
        spec = self.config.inputs
        steps, valid = window_steps(step, spec.num_frames, spec.frame_stride)
        wanted = sorted(set(steps[valid].tolist()))
        records = dict(zip(wanted, self.ds.read_steps(episode, wanted)))
        current = records[step]
        images = np.zeros((spec.num_frames, *current.images.shape), np.uint8)
        recorded = np.full(spec.num_frames, np.nan)
        for j, (s, ok) in enumerate(zip(steps, valid)):
            if ok:
                images[j], recorded[j] = records[int(s)].images, records[int(s)].time_s
        nominal = nominal_frame_times(spec.num_frames, spec.frame_stride, self.ds.info.decision_dt_s)
        pose = current.gnss_pose if current.gnss_pose is not None else current.pose
        state = model_inputs(spec, self.tokenizer, images=images, frame_mask=valid,
                             frame_time=frame_times(nominal, recorded, valid), azimuths=self.azimuths, pose=pose,
                             route_xy=route_xy, turns=turns, scene=current.scene)
        return state, current

    def unlabelled(self, episode: int, step: int) -> bool:
        """A recorded drive's step (``serving.recording``: per-step ``step_extras`` in the episode's
        meta) without a label to learn from: the operator had taken over (what was driven is not
        known), or, for SFT, the robot stood for a safety stop (not a trajectory to imitate), or its
        record was lost (a recovered step: either could have been)."""
        extras = self.ds.episodes[episode]["meta"].get(E.STEP_EXTRAS)
        if not isinstance(extras, list) or step >= len(extras):
            return False
        if E.MISSING_EXTRAS in extras[step]:
            return True                  # a recovered step whose record was lost: a stop or takeover, maybe
        taken_over, stopped = bool(extras[step].get("takeover")), extras[step].get("stop") is not None
        return taken_over or (stopped and self.config.mode != "iql")

    def sample(self, index: int, rng: np.random.Generator) -> dict | None:
        """The sample at flat index `index`; None for a bad record when skip_bad is set."""
        episode, step = self.locate(int(index))
        last = self.ds.episode_length(episode) - 1
        try:
            if self.config.mode == "iql" and step == last and self.ds.episodes[episode]["meta"].get("truncated"):
                return None              # a truncated episode's last step has no next state
            if self.unlabelled(episode, step):
                return None
            route_xy, key = self.choose_route(episode, rng)
            turns = self._turns(key, route_xy)               # corners do not move with a shift
            route_xy = self.shift_route(route_xy, rng)
            state, current = self._state(episode, step, route_xy, turns)
            out = {**state, "trajectory": (current.expert_trajectory / self.scale).astype(np.float32)}
            if self.config.walkway_targets:
                out.update(walkway_target(current.scene))
            if self.config.mode == "iql":
                if step == last and not current.done:
                    return None
                next_state, _ = self._state(episode, min(step + 1, last), route_xy, turns)
                out.update({"action": (current.action / self.scale).astype(np.float32),
                            "reward": np.float32(reward(current.reward_terms, self.weights)),
                            "done": np.bool_(current.done)})
                out.update({f"next_{k}": v for k, v in next_state.items()})
            return out
        except E.DatasetError as err:
            if not self.config.skip_bad:
                raise
            self.skipped += 1
            logging.warning("skipping bad sample (episode %d step %d): %s", episode, step, err)
            return None


def walkway_target(scene: np.ndarray | None) -> dict[str, np.ndarray]:
    """The auxiliary walkway head's target of a step's scene features (None: the step has none):
    ``walkway`` (F,) float32 scaled to O(1) and ``walkway_mask`` () bool."""
    scale = scene_lib.SCALE[:walkway_lib.NUM_GEOMETRY]
    if scene is None:
        return {"walkway": np.zeros(len(scale), np.float32), "walkway_mask": np.bool_(False)}
    return {"walkway": (np.asarray(scene, np.float32)[:len(scale)] / scale).astype(np.float32),
            "walkway_mask": np.bool_(True)}


class _Sample(grain.transforms.RandomMap):
    def __init__(self, sampler):
        self.sampler = sampler

    def random_map(self, index, rng):
        return self.sampler.sample(index, rng)


class _VideoQASample(grain.transforms.RandomMap):
    def __init__(self, dataset: vqa.VideoQADataset, config: PipelineConfig, tokenizer: Tokenizer):
        self.dataset, self.config, self.tokenizer = dataset, config, tokenizer

    def random_map(self, index, rng):
        del rng
        try:
            example = self.dataset[int(index)]
        except E.DatasetError as err:
            if not self.config.skip_bad:
                raise
            logging.warning("skipping bad VideoQA example: %s", err)
            return None
        spec = self.config.inputs
        return vqa.make_videoqa_sample(example, self.tokenizer, num_frames=spec.num_frames,
                                       max_tokens=self.config.videoqa_max_tokens, image_size=spec.image_size,
                                       chat_format=spec.chat_format)


# ----------------------------------------------------------------------------- pipelines

def _tokenizer(config: PipelineConfig) -> Tokenizer:
    return Tokenizer.from_json(config.tokenizer_json) if config.tokenizer_json else Tokenizer.default()


def _shard() -> tuple[int, int]:
    return jax.process_index(), jax.process_count()


class ProcessBlocks(grain.MapDataset):
    """Process ``index`` of ``count``'s share of a global sample stream, in blocks of ``block``:
    of every ``count * block`` consecutive samples it gets the ``index``-th ``block``.

    With ``block`` = the per-process batch size, the processes' batches laid side by side (as
    ``jax.make_array_from_process_local_data`` does) are exactly the global batch one process would
    read, row for row, so a run computes the same on any number of processes.
    """

    def __init__(self, parent: grain.MapDataset, index: int, count: int, block: int):
        super().__init__(parent)
        self._index, self._count, self._block = index, count, block

    def __len__(self) -> int:
        return len(self._parent) // self._count

    def global_index(self, index: int) -> int:
        group, offset = divmod(index, self._block)
        return (group * self._count + self._index) * self._block + offset

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        return self._parent[self.global_index(index)]

    def __str__(self) -> str:
        return f"ProcessBlocks(index={self._index}, count={self._count}, block={self._block})"


def _mixed(sources: Sequence[tuple[int, grain.transforms.RandomMap]], weights: Sequence[float],
           config: PipelineConfig, salt: int, shard: tuple[int, int], block: int) -> grain.MapDataset:
    """(length, sample transform) per dataset -> indices shuffled per epoch, repeated, mapped (the
    map after the repeat, so each epoch draws fresh randomness: HTL routes), mixed, then this
    process's ``ProcessBlocks`` of ``block`` samples."""
    parts = []
    for i, (length, transform) in enumerate(sources):
        ds = grain.MapDataset.range(length)
        if config.shuffle:
            ds = ds.shuffle(seed=config.seed * 1000 + salt * 100 + i)
        ds = ds.repeat(config.num_epochs or None)
        parts.append(ds.random_map(transform, seed=config.seed * 1000 + salt * 100 + i + 50))
    mixed = parts[0] if len(parts) == 1 else grain.MapDataset.mix(parts, weights=list(weights))
    return mixed if shard[1] == 1 else ProcessBlocks(mixed, *shard, block)


def _per_process(batch_size: int, name: str, count: int) -> int:
    if batch_size % count:
        raise ValueError(f"{name}: global batch {batch_size} is not divisible by {count} JAX processes")
    return batch_size // count


def navigation_dataset(config: PipelineConfig, *, salt: int = 0, shard: tuple[int, int] | None = None,
                       block: int = 1) -> grain.MapDataset:
    """Per-sample MapDataset (mixture of the navigation datasets); shard = (index, count) of this
    JAX process (default: jax.process_index(), jax.process_count()), in blocks of ``block``
    samples (``ProcessBlocks``)."""
    tokenizer = _tokenizer(config)
    sources = []
    for path, _ in config.datasets:
        sampler = NavigationSampler(E.open_dataset(path), config, tokenizer)
        sources.append((len(sampler), _Sample(sampler)))
    return _mixed(sources, [w for _, w in config.datasets], config, salt, shard or _shard(), block)


def videoqa_dataset(config: PipelineConfig, *, salt: int = 1, shard: tuple[int, int] | None = None,
                    block: int = 1) -> grain.MapDataset:
    """Per-sample MapDataset over the VideoQA datasets (mixture, this process's shard)."""
    tokenizer = _tokenizer(config)
    sources = []
    for path, _ in config.videoqa_datasets:
        ds = vqa.VideoQADataset(path)
        sources.append((len(ds), _VideoQASample(ds, config, tokenizer)))
    return _mixed(sources, [w for _, w in config.videoqa_datasets], config, salt, shard or _shard(), block)


def _batched(ds: grain.MapDataset, batch_size: int, config: PipelineConfig) -> grain.IterDataset:
    options = grain.ReadOptions(num_threads=config.read_threads, prefetch_buffer_size=config.prefetch_buffer)
    return ds.to_iter_dataset(options).batch(batch_size, drop_remainder=True)


def make_pipeline(config: PipelineConfig, *, shard: tuple[int, int] | None = None) -> grain.IterDataset:
    """The training input pipeline: iterate it for numpy batches (leading dim = per-process batch).

    With navigation datasets only: navigation (or IQL) batches. With VideoQA only: VideoQA batches.
    With both and videoqa_batch_size > 0: {"navigation": batch, "videoqa": batch} per step.
    shard: (process index, process count); default this JAX process's. Each process gets its
    batch_size / count rows of each global batch (``ProcessBlocks``): side by side, the processes'
    batches are the global batch of one process.
    """
    shard = shard or _shard()
    streams = {}
    if config.datasets:
        rows = _per_process(config.batch_size, "batch_size", shard[1])
        streams["navigation"] = _batched(navigation_dataset(config, shard=shard, block=rows), rows, config)
    if config.videoqa_datasets and (config.videoqa_batch_size or not config.datasets):
        rows = _per_process(config.videoqa_batch_size or config.batch_size, "videoqa_batch_size", shard[1])
        streams["videoqa"] = _batched(videoqa_dataset(config, shard=shard, block=rows), rows, config)
    if len(streams) == 1:
        return next(iter(streams.values()))
    zipped = grain.experimental.ZipIterDataset(list(streams.values()))
    return zipped.map(lambda pair: dict(zip(streams, pair)))
