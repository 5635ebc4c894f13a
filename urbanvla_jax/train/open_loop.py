"""The open-loop check: does a policy use its cameras to find the walkway on nav-app routes?

On held-out frames of nav-app-route episodes (the expert's and recovery states of the perturbed
and drifting experts, every step labelled with the expert's plan), the predicted trajectory is
compared with the label by three policies on the same samples:

* the policy;
* the policy fed mid-grey frames (what its cameras carry);
* blind pure pursuit of the sample's roadbook (``sim.route_follower``: where the blind follower,
  driving N decisions from the sample's pose, would be).

The number that matters is the lateral error of the last waypoint (metres, egocentric y; 4 s
ahead): a policy that corrects the nav-app route from its cameras has a clearly smaller one than
both others. The lateral error of waypoint 1 (the one the tracking controller executes) is
reported beside it. It takes seconds, so SFT logs it during training (``eval.open_loop``, plotted in
``curves.png``) and ``bench/open_loop.py`` prints it per (task, split, behaviour).
"""
from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Iterator, Sequence

import grain
import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.data import collect, pipeline
from urbanvla_jax.data import episodes as E
from urbanvla_jax.keys import ROADBOOK_KEY
from urbanvla_jax.models import heads
from urbanvla_jax.models.urbanvla import UrbanVLA, UrbanVLAConfig, navigation_keys
from urbanvla_jax.sim.route_follower import route_follower_trajectory

# Behaviour policies of the held-out episodes: on-route states and two kinds of recovery states.
BEHAVIOURS = collect.SIM_BEHAVIOURS
GREY = 128
# Per-sample errors, for the policy, "grey_" the policy on grey frames, "follower_" pure pursuit.
ERRORS = ("mse", "ade_m", "fde_m", "lateral_m", "first_lateral_m")
PREFIXES = ("", "grey_", "follower_")

Predict = Callable[..., jax.Array]


def errors(prediction: jax.Array, target: jax.Array, scale) -> dict[str, jax.Array]:
    """Per-sample errors of normalised trajectories.

    Args:
      prediction, target: (B, N, 3) normalised (x, y, yaw) waypoints (``heads.normalize``).
      scale: (3,) the trajectory scale (x m, y m, yaw rad).
    Returns:
      ``{"mse": normalised MSE, "ade_m" / "fde_m": mean / last waypoint distance (m),
      "lateral_m" / "first_lateral_m": |y| error of the last / first waypoint (m)}``, each (B,).
    """
    p, t = heads.denormalize(prediction, scale), heads.denormalize(target, scale)
    distance = jnp.linalg.norm(p[..., :2] - t[..., :2], axis=-1)
    return {"mse": jnp.mean((prediction - target) ** 2, axis=(1, 2)), "ade_m": distance.mean(-1),
            "fde_m": distance[:, -1], "lateral_m": jnp.abs(p[:, -1, 1] - t[:, -1, 1]),
            "first_lateral_m": jnp.abs(p[:, 0, 1] - t[:, 0, 1])}


def follower(roadbook: jax.Array, num_waypoints: int) -> jax.Array:
    """(B, N, 3) egocentric timed trajectories (m, rad) of the blind follower's pure pursuit along
    roadbooks (B, R, 2) egocentric metres: its poses after each of N decisions from the origin,
    each decision the arc to its trajectory's waypoint 1 (as ``sim.env.track_motion`` drives it)."""
    def drive(route):
        def decide(pose, _):
            first = route_follower_trajectory(pose, route, jnp.int32(route.shape[0]), num_waypoints=1)[0]
            c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
            after = jnp.stack([pose[0] + c * first[0] - s * first[1], pose[1] + s * first[0] + c * first[1],
                               pose[2] + first[2]])
            return after, after

        return jax.lax.scan(decide, jnp.zeros(3), None, length=num_waypoints)[1]

    return jax.vmap(drive)(roadbook)


def make_errors_fn(predict: Predict, scale: Sequence[float]):
    """Jitted ``(params, inputs, roadbook, target) -> {prefix + error: (B,)}`` for ``PREFIXES``.

    ``predict(params, **inputs)`` returns (B, N, 3) normalised trajectories; ``inputs`` hold
    ``images`` (B, F, C, H, W, 3) uint8, replaced by ``GREY`` for the "grey_" errors; ``roadbook``
    (B, R, 2) egocentric metres is followed by pure pursuit; ``target`` (B, N, 3) normalised labels.
    """
    scale = tuple(float(s) for s in scale)

    @jax.jit
    def run(params, inputs, roadbook, target):
        out = {}
        for prefix, images in (("", inputs["images"]), ("grey_", jnp.full_like(inputs["images"], GREY))):
            prediction = predict(params, **{**inputs, "images": images})
            out.update({prefix + k: v for k, v in errors(prediction, target, scale).items()})
        pursuit = heads.normalize(follower(roadbook, target.shape[1]), scale)
        out.update({"follower_" + k: v for k, v in errors(pursuit, target, scale).items()})
        return out

    return run


@functools.lru_cache
def errors_fn(model: UrbanVLAConfig):
    """``make_errors_fn`` of an ``UrbanVLA`` (one compile serves every run of the same model)."""
    module = UrbanVLA(model)

    def predict(params, **inputs):
        return module.apply({"params": params}, **inputs, method=UrbanVLA.navigate).trajectory

    return make_errors_fn(predict, model.trajectory_scale)


def heldout_datasets(tasks: Sequence[str], splits: Sequence[str], behaviours: Sequence[str], *,
                     episodes: int, collect_seed: int, image_size: int, num_waypoints: int,
                     cache_dir: str, max_steps: int = 0, progress: bool = False) -> dict[str, str]:
    """``{"task/split/behaviour": dataset dir}`` of nav-app-route episodes, collected into the cache
    when missing. Collection seed ``collect_seed`` gives episode seeds ``100,000 * collect_seed ..``:
    0 development seeds (for choosing a recipe), 1 and up seeds no training or tuning uses."""
    out = {}
    for task in tasks:
        for split in splits:
            for behaviour in behaviours:
                config = collect.CollectConfig(
                    task=task, split=split, episodes=episodes, out="-", policy=behaviour, seed=collect_seed,
                    batch_size=min(8, episodes), image_size=image_size, route_noise="app",
                    num_waypoints=num_waypoints, max_steps=max_steps)
                root = collect.cached(config, cache_dir, progress=progress)
                E.validate(root)
                out[f"{task}/{split}/{behaviour}"] = root
    return out


def check_pipeline(pipe: pipeline.PipelineConfig) -> pipeline.PipelineConfig:
    """The pipeline of a run restricted to what the check reads: its navigation samples in order,
    once, with the nav-app route as recorded (no HTL, no shift, no VideoQA), and the roadbook's
    waypoints (pure pursuit follows them) whether or not the model reads them."""
    return dataclasses.replace(pipe, inputs=dataclasses.replace(pipe.inputs, roadbook_token=True), shuffle=False,
                               num_epochs=1, htl_probability=0.0, roadbook_shift_m=0.0, videoqa_datasets=(),
                               videoqa_batch_size=0)


def batches(pipe: pipeline.PipelineConfig, keys: Sequence[str], max_samples: int,
            batch_size: int = 32) -> Iterator[dict]:
    """Host batches of ``max_samples`` samples of ``check_pipeline(pipe)`` evenly spaced over its
    episodes (all of them when there are fewer; every process reads them all; the last batch may be
    short): the model's ``keys``, ``roadbook`` (B, R, 2) egocentric metres and ``trajectory``
    (B, N, 3) normalised labels."""
    config = check_pipeline(pipe)
    samples = pipeline.navigation_dataset(config, shard=(0, 1))
    samples = samples[::max(1, len(samples) // max_samples)][:max_samples].map(
        lambda s: {k: v for k, v in s.items() if k in {*keys, ROADBOOK_KEY, "trajectory"}})
    options = grain.ReadOptions(num_threads=config.read_threads, prefetch_buffer_size=config.prefetch_buffer)
    yield from samples.to_iter_dataset(options).batch(batch_size, drop_remainder=False)


def check(run_errors, params, cells: dict[str, Iterator[dict]] | dict[str, list[dict]],
          keys: Sequence[str]) -> dict[str, dict[str, float]]:
    """``{cell: {prefix + error: mean over its samples, "samples": count}}`` of ``make_errors_fn``."""
    result = {}
    for cell, cell_batches in cells.items():
        parts: dict[str, list[np.ndarray]] = {}
        for b in cell_batches:
            values = jax.device_get(run_errors(params, {k: b[k] for k in keys}, b[ROADBOOK_KEY], b["trajectory"]))
            for k, v in values.items():
                parts.setdefault(k, []).append(np.asarray(v))
        if not parts:
            raise ValueError(f"open-loop check: cell {cell} has no samples")
        result[cell] = {k: float(np.concatenate(v).mean()) for k, v in parts.items()}
        result[cell]["samples"] = int(sum(len(v) for v in parts["mse"]))
    return result


def cell_mean(result: dict[str, dict[str, float]]) -> dict[str, float]:
    """The mean of every error over the cells of ``check`` (each cell weighs the same)."""
    cells = list(result.values())
    return {k: float(np.mean([c[k] for c in cells])) for k in cells[0] if k != "samples"}


def metrics(result: dict[str, dict[str, float]]) -> dict[str, float]:
    """The logged metrics of a check: ``open_loop_<prefix><error>`` of ``cell_mean``."""
    return {f"open_loop_{k}": v for k, v in cell_mean(result).items()}


def make_validation(model: UrbanVLAConfig, pipes: Callable[[], dict[str, pipeline.PipelineConfig]],
                    max_samples: int) -> Callable[[], Callable[[object], dict[str, float]]]:
    """The loop's ``make_validation``: ``pipes()`` (called once, when training starts) gives one
    run pipeline per cell; ``max_samples`` samples of each are read into memory once and
    every call ``params -> metrics`` checks the params on them."""
    def build():
        keys = navigation_keys(model)
        cells = {cell: list(batches(pipe, keys, max_samples)) for cell, pipe in pipes().items()}
        run_errors = errors_fn(model)
        return lambda params: metrics(check(run_errors, params, cells, keys))

    return build
