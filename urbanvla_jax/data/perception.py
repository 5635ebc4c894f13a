"""Frames for the perception stage: simulator camera frames with privileged labels, rendered on the fly.

A *scene* is one simulator episode (``sim.env.make_episode``): a world of the split, its
reference route and, for SocialNav scenes, its pedestrians. ``FrameSource`` holds a pool of
scenes and renders *groups*: ``frames_per_group`` robot poses of one scene in one jitted,
vmapped ``render_labelled`` call. Group ``g`` depends on ``(seed, g)`` alone, so a stream of
groups is deterministic, resumes exactly from its index and splits over JAX processes by index.

Poses cover what a policy meets: an arc position along the reference route (a share of them
within ``corner_window_m`` of a route corner), a lateral offset across the corridor and a
heading off the route's direction; positions inside buildings are redrawn.

A batch (``make_stream``) holds, for B frames of the rig's C cameras:

* ``images``: (B, C, H, W, 3) uint8;
* ``semantic``: (B, C, Gh, Gw, K) float32, the fraction of each patch's pixels of each
  ``sim.render.PixelClass``;
* ``log_depth``: (B, C, Gh, Gw) float32, the mean over each patch of log depth (log metres);
* ``geometry``: (B, 6) float32 ``sim.walkway.GEOMETRY_FIELDS`` of the frame's pose.

Rendering a batch costs about a fifth of a training step on it (``bench/perception.py`` prints
both), which is why frames are rendered on the fly rather than cached.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import grain
import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax import geometry
from urbanvla_jax.data.pipeline import ProcessBlocks
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import walkway as walkway_lib
from urbanvla_jax.sim import world as world_lib

# Stream length: groups are indexed, never exhausted in practice.
_GROUPS = 2 ** 40


@dataclasses.dataclass(frozen=True)
class FrameConfig:
    """Where frames come from and how poses are drawn (lengths m, angles rad).

    Attributes:
      split: world split of the scenes (``train`` for training; ``test`` / ``unseen`` held out).
      scenes: number of scenes in the pool; scene ``k`` is episode seed ``scene_seed + k``.
      socialnav_every: every this many scenes is a SocialNav one (with pedestrians); 0 = none.
      frames_per_group: poses rendered together from one scene.
      image_size: square camera size (px).
      lateral_m: lateral offsets from the route, uniform in [-lateral_m, lateral_m].
      heading_rad: heading offsets from the route direction, uniform in [-heading_rad, heading_rad].
      corner_fraction / corner_window_m: share of poses drawn within corner_window_m of a corner.
      seed: seed of the pose draws.
    """

    split: str = "train"
    scenes: int = 32
    scene_seed: int = 0
    socialnav_every: int = 2
    frames_per_group: int = 8
    image_size: int = 64
    lateral_m: float = 2.5
    heading_rad: float = 0.6
    corner_fraction: float = 0.3
    corner_window_m: float = 8.0
    seed: int = 0

    def __post_init__(self):
        if self.split not in world_lib.SPLITS:
            raise ValueError(f"FrameConfig.split: expected one of {world_lib.SPLITS}, got {self.split!r}")
        for name in ("scenes", "frames_per_group", "image_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"FrameConfig.{name}: expected an integer >= 1, got {value!r}")
        if self.socialnav_every < 0:
            raise ValueError(f"FrameConfig.socialnav_every: expected >= 0, got {self.socialnav_every}")
        for name in ("lateral_m", "heading_rad", "corner_window_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ValueError(f"FrameConfig.{name}: expected a finite number >= 0, got {value!r}")
        if not 0.0 <= self.corner_fraction <= 1.0:
            raise ValueError(f"FrameConfig.corner_fraction: expected in [0, 1], got {self.corner_fraction}")


@dataclasses.dataclass(frozen=True)
class Scene:
    """One scene of the pool: world, reference route, pedestrians (P, 2) m and their validity (P,)."""

    world: world_lib.World
    route: walkway_lib.ReferenceRoute
    ped_xy: np.ndarray
    ped_valid: np.ndarray


def make_scene(config: FrameConfig, index: int) -> Scene:
    """Scene ``index`` of the pool (numpy; deterministic)."""
    social = config.socialnav_every > 0 and index % config.socialnav_every == config.socialnav_every - 1
    size = config.image_size
    env = env_lib.EnvConfig(task="socialnav" if social else "pointnav", split=config.split,
                            camera=render_lib.CameraConfig(height=size, width=size))
    params = env_lib.make_episode(env, config.scene_seed + index)
    length = int(np.searchsorted(params.reference_arc, params.reference_length_m, side="left")) + 1
    route = walkway_lib.ReferenceRoute.create(np.asarray(params.reference_route)[:length])
    return Scene(params.world, route, np.asarray(params.pedestrians.xy, np.float32),
                 np.asarray(params.pedestrians.valid, bool))


def _building(world: world_lib.World, xy: np.ndarray) -> np.ndarray:
    """(...,) bool: points (..., 2) m inside a building or off the raster."""
    semantic, inside = world_lib.semantic_at_points(world, xy)
    return ~inside | (semantic == world_lib.Semantic.BUILDING)


def sample_poses(scene: Scene, config: FrameConfig, rng: np.random.Generator, count: int) -> np.ndarray:
    """(count, 3) world [x, y, yaw] robot poses around the scene's reference route."""
    route = scene.route
    s = rng.uniform(0.0, route.length_m, count)
    if len(route.corner_arc):
        near = rng.random(count) < config.corner_fraction
        around = route.corner_arc[rng.integers(len(route.corner_arc), size=count)]
        s = np.where(near, around + rng.uniform(-config.corner_window_m, config.corner_window_m, count), s)
    s = np.clip(s, 0.0, route.length_m)
    on_route = geometry.interpolate(route.xy, s, route.arc)
    direction = walkway_lib.heading_at(route, s, walkway_lib.WalkwayConfig().heading_window_m)
    normal = np.stack([-np.sin(direction), np.cos(direction)], -1)
    lateral = rng.uniform(-config.lateral_m, config.lateral_m, count)
    xy = on_route + lateral[:, None] * normal
    for _ in range(8):                         # redraw the offsets of poses inside buildings
        bad = _building(scene.world, xy)
        if not bad.any():
            break
        lateral = np.where(bad, rng.uniform(-1.0, 1.0, count) * np.abs(lateral), lateral)
        xy = on_route + lateral[:, None] * normal
    xy = np.where(_building(scene.world, xy)[:, None], on_route, xy)
    yaw = direction + rng.uniform(-config.heading_rad, config.heading_rad, count)
    return np.concatenate([xy, yaw[:, None]], -1).astype(np.float32)


@functools.partial(jax.jit, static_argnames=("camera", "grid"))
def _render_group(world, poses, ped_xy, ped_valid, camera: render_lib.CameraConfig, grid: tuple[int, int]):
    """Frames and patch targets of poses (F, 3) in one world: see the module docstring."""
    images, pixel_class, depth = jax.vmap(render_lib.render_labelled, in_axes=(None, 0, None, None, None))(
        world, poses, ped_xy, ped_valid, camera)
    f, c, h, w = pixel_class.shape
    gh, gw = grid
    onehot = jax.nn.one_hot(pixel_class, render_lib.NUM_PIXEL_CLASSES, dtype=jnp.float32)
    semantic = onehot.reshape(f, c, gh, h // gh, gw, w // gw, -1).mean(axis=(3, 5))
    log_depth = jnp.log(jnp.maximum(depth, 0.05)).reshape(f, c, gh, h // gh, gw, w // gw).mean(axis=(3, 5))
    return images, semantic, log_depth


class FrameSource:
    """Renders groups of labelled frames from a pool of scenes (built on first use)."""

    def __init__(self, config: FrameConfig, grid: tuple[int, int]):
        size = config.image_size
        if size % grid[0] or size % grid[1]:
            raise ValueError(f"image_size {size} is not divisible by the patch grid {grid}")
        self.config, self.grid = config, tuple(grid)
        self.camera = render_lib.CameraConfig(height=size, width=size)
        self._scenes: dict[int, Scene] = {}

    def scene(self, index: int) -> Scene:
        if index not in self._scenes:
            self._scenes[index] = make_scene(self.config, index)
        return self._scenes[index]

    def draw(self, index: int) -> tuple[Scene, np.ndarray]:
        """(scene, poses (F, 3)) of group ``index``."""
        config = self.config
        rng = np.random.default_rng([config.seed, int(index)])
        scene = self.scene(int(rng.integers(config.scenes)))
        return scene, sample_poses(scene, config, rng, config.frames_per_group)

    def group(self, index: int) -> dict[str, np.ndarray]:
        """Group ``index``: ``frames_per_group`` frames of one scene (batch keys, leading dim F)."""
        scene, poses = self.draw(index)
        images, semantic, log_depth = _render_group(scene.world, poses, scene.ped_xy, scene.ped_valid,
                                                    self.camera, self.grid)
        return {"images": np.asarray(images), "semantic": np.asarray(semantic),
                "log_depth": np.asarray(log_depth),
                "geometry": walkway_lib.walkway_geometry(scene.world, scene.route, poses)}

    def frames(self, groups: int, start: int = 0) -> dict[str, np.ndarray]:
        """Groups ``start .. start + groups - 1`` concatenated (leading dim groups * F)."""
        parts = [self.group(g) for g in range(start, start + groups)]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _merge_groups(batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {k: v.reshape(-1, *v.shape[2:]) for k, v in batch.items()}


def make_stream(source: FrameSource, batch_size: int, *, shard: tuple[int, int] | None = None,
                read_threads: int = 0, prefetch_buffer: int = 0) -> grain.IterDataset:
    """Batches of ``batch_size`` frames (global; this process's share of each) from ``source``.

    By default groups are rendered in the iterating thread, between training steps: prefetch
    threads would run beside XLA's own thread pool (slower on 2 cores, BENCHMARKS "Perception
    pretraining") and keep rendering after the iterator is dropped.

    ``batch_size`` must be a multiple of ``frames_per_group`` times the process count; process
    ``i`` of ``n`` reads every group of its ``ProcessBlocks``, so that the processes' batches side by
    side are the batch one process would read.
    """
    per_group = source.config.frames_per_group
    index, count = shard or (jax.process_index(), jax.process_count())
    if batch_size % (per_group * count):
        raise ValueError(f"batch_size: expected a multiple of frames_per_group ({per_group}) x {count} "
                         f"JAX processes, got {batch_size}")
    local_groups = batch_size // per_group // count
    ds = grain.MapDataset.range(_GROUPS)
    if count > 1:
        ds = ProcessBlocks(ds, index, count, local_groups)
    ds = ds.map(source.group)
    options = grain.ReadOptions(num_threads=read_threads, prefetch_buffer_size=prefetch_buffer)
    return ds.to_iter_dataset(options).batch(local_groups, drop_remainder=True).map(_merge_groups)
