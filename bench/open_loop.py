"""Open-loop trajectory error on held-out nav-app-route frames: the policy against the expert's labels.

    python bench/open_loop.py --runs RUN [RUN ...] [--episodes 6] [--collect-seed 1] \
        [--tasks pointnav,socialnav] [--splits test] [--behaviours expert,noisy_expert,drifting_expert] \
        [--max-samples 768] [--json OUT]

Held-out datasets are collected once into the dataset cache, on worlds of the held-out splits: per
(task, split, behaviour policy), ``--episodes`` episodes of collection seed ``--collect-seed`` (episode
seeds ``100,000 * collect_seed ..``: 1 and up give seeds above 10,000, for reported numbers; 0 gives
development seeds, for choosing a recipe) on nav-app
routes, every step labelled with the expert's plan, so that the perturbed and drifting behaviours
give recovery states. For each run it prints, on the same samples (nav-app routes as recorded, no
HTL), the normalised trajectory MSE, the average and final waypoint errors (m) and the lateral
error at the last waypoint (m), and the same with mid-grey camera frames (what the cameras carry)
and for blind pure pursuit of the sample's roadbook (``sim.route_follower``: what the blind
follower would do). A policy that uses its eyes has clearly smaller errors than both.
"""
from __future__ import annotations

import argparse
import dataclasses
import functools
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.data import collect, pipeline
from urbanvla_jax.data import episodes as E
from urbanvla_jax.models import heads
from urbanvla_jax.models.urbanvla import UrbanVLA, navigation_keys
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.sim.route_follower import route_follower_trajectory
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import sft

DEFAULT_CACHE = "~/.cache/urbanvla_jax/datasets"


def heldout_datasets(tasks, splits, behaviours, episodes: int, collect_seed: int, image_size: int,
                     num_waypoints: int, cache_dir: str) -> dict[str, str]:
    """``{"task/split/behaviour": dataset dir}``, collected into the cache when missing."""
    out = {}
    for task in tasks:
        for split in splits:
            for behaviour in behaviours:
                config = collect.CollectConfig(
                    task=task, split=split, episodes=episodes, out="-", policy=behaviour, seed=collect_seed,
                    batch_size=min(8, episodes), image_size=image_size, route_noise="app",
                    num_waypoints=num_waypoints)
                root = collect.cached(config, cache_dir, progress=False)
                E.validate(root)
                out[f"{task}/{split}/{behaviour}"] = root
    return out


def errors(prediction, target, scale) -> dict[str, np.ndarray]:
    """Per-sample errors of (B, N, 3) normalised trajectories: mse, ade_m, fde_m, lateral_m (last waypoint)."""
    p, t = heads.denormalize(prediction, scale), heads.denormalize(target, scale)
    distance = jnp.linalg.norm(p[..., :2] - t[..., :2], axis=-1)
    return {"mse": jnp.mean((prediction - target) ** 2, axis=(1, 2)), "ade_m": distance.mean(-1),
            "fde_m": distance[:, -1], "lateral_m": jnp.abs(p[:, -1, 1] - t[:, -1, 1])}


def follower(roadbook, num_waypoints: int):
    """(B, N, 3) egocentric trajectories of blind pure pursuit along roadbooks (B, R, 2) m."""
    plan = lambda route: route_follower_trajectory(  # noqa: E731
        jnp.zeros(3), route, jnp.int32(route.shape[0]), num_waypoints=num_waypoints)
    return jax.vmap(plan)(roadbook)


@functools.lru_cache
def errors_fn(model_config):
    """Jitted ``(params, inputs, roadbook, target) -> per-sample errors`` of a model (one compile
    serves every run of the same model)."""
    model = UrbanVLA(model_config)
    scale = tuple(model_config.trajectory_scale)

    @jax.jit
    def run_errors(params, inputs, roadbook, target):
        out = {}
        for name, images in (("", inputs["images"]), ("grey_", jnp.full_like(inputs["images"], 128))):
            prediction = model.apply({"params": params}, **{**inputs, "images": images},
                                     method=UrbanVLA.navigate).trajectory
            out.update({name + k: v for k, v in errors(prediction, target, scale).items()})
        out.update({"follower_" + k: v for k, v in errors(
            heads.normalize(follower(roadbook, target.shape[1]), scale), target, scale).items()})
        return out

    return run_errors


def evaluate_run(run: str, datasets: dict[str, str], max_samples: int, batch: int = 32) -> dict:
    record, params, step = policy_checkpoint.restore(run, field="--runs")
    config = config_lib.from_json((Path(run) / "config.json").read_text())
    keys = navigation_keys(record.model)
    run_errors = errors_fn(record.model)

    result = {"run": run, "step": step}
    for cell, root in datasets.items():
        pipe = dataclasses.replace(
            sft.pipeline_config(config, record.inputs, [root], tokenizer_json=record.tokenizer_json),
            batch_size=batch, shuffle=False, num_epochs=1, htl_probability=0.0, roadbook_shift_m=0.0,
            videoqa_batch_size=0)
        parts: dict[str, list] = {}
        count = 0
        for b in pipeline.make_pipeline(pipe):
            if count >= max_samples:
                break
            values = jax.device_get(run_errors(params, {k: b[k] for k in keys}, b["roadbook"], b["trajectory"]))
            for k, v in values.items():
                parts.setdefault(k, []).append(np.asarray(v))
            count += len(b["trajectory"])
        result[cell] = {k: float(np.concatenate(v)[:max_samples].mean()) for k, v in parts.items()}
        result[cell]["samples"] = min(count, max_samples)
    return result


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", nargs="+", required=True)
    parser.add_argument("--episodes", type=int, default=6)
    parser.add_argument("--collect-seed", type=int, default=1)
    parser.add_argument("--tasks", default="pointnav,socialnav")
    parser.add_argument("--splits", default="test")
    parser.add_argument("--behaviours", default="expert,noisy_expert,drifting_expert")
    parser.add_argument("--max-samples", type=int, default=768)
    parser.add_argument("--cache-dir", default=DEFAULT_CACHE)
    parser.add_argument("--json", default=None)
    args = parser.parse_args(argv)
    if args.collect_seed < 0:
        parser.error(f"--collect-seed: expected >= 0, got {args.collect_seed}")
    record, _ = policy_checkpoint.read_record(args.runs[0], field="--runs")
    datasets = heldout_datasets(args.tasks.split(","), args.splits.split(","), args.behaviours.split(","),
                                args.episodes, args.collect_seed, int(record.model.image_size[0]),
                                record.model.num_waypoints, args.cache_dir)
    header = ["run", "cell", "samples", "MSE", "ADE m", "FDE m", "lateral m", "grey: FDE m", "grey: lateral m",
              "pure pursuit: FDE m", "pure pursuit: lateral m"]
    print("| " + " | ".join(header) + " |\n|" + "---|" * len(header), flush=True)
    results = {}
    for run in args.runs:
        result = evaluate_run(run, datasets, args.max_samples)
        results[run] = result
        cells = [c for c in result if "/" in c]
        mean = {k: float(np.mean([result[c][k] for c in cells])) for k in result[cells[0]] if k != "samples"}
        for cell in [*cells, "mean"]:
            r = mean if cell == "mean" else result[cell]
            samples = sum(result[c]["samples"] for c in cells) if cell == "mean" else r["samples"]
            print(f"| {run} | {cell} | {samples} | {r['mse']:.4f} | {r['ade_m']:.3f} | {r['fde_m']:.3f} | "
                  f"{r['lateral_m']:.3f} | {r['grey_fde_m']:.3f} | {r['grey_lateral_m']:.3f} | "
                  f"{r['follower_fde_m']:.3f} | {r['follower_lateral_m']:.3f} |", flush=True)
        result["mean"] = mean
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2))
    return results


if __name__ == "__main__":
    main()
