"""Simulator throughput: batched decisions per second (5 physics substeps + a 4-camera render).

    python bench/sim_throughput.py [--batches 1,8,32,128] [--sizes 64,128] [--seconds 3]

Each decision is one `env.step` (SocialNav: pedestrians + contacts at 10 Hz, 5 substeps) plus
the 4 x H x W render of the observation, jitted and vmapped over the batch. Baselines measured
in the same run: the physics-only step (render=False) at the same batch size, and batch 1 at
the same resolution. Prints a markdown table.
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.sim import env, render


def tiled_params(config: env.EnvConfig, batch: int, distinct: int):
    """Batch of `batch` episodes made of `distinct` generated ones repeated (generation is numpy
    and not what is measured)."""
    base = env.make_params(config, list(range(distinct)))
    index = np.arange(batch) % distinct
    return jax.device_put(jax.tree.map(lambda x: np.asarray(x)[index], base))


def decisions_per_second(params, batch: int, seconds: float) -> float:
    trajectory = jnp.tile(jnp.stack([1.5 * jnp.arange(1, 9), jnp.zeros(8), jnp.zeros(8)], -1),
                          (batch, 1, 1))                                  # 1.5 m a decision, straight
    state, obs = env.batch_reset(params, jax.random.split(jax.random.key(0), batch))
    state, obs, *_ = env.batch_step(params, state, trajectory)     # compile
    jax.block_until_ready(obs.images)
    calls, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        state, obs, *_ = env.batch_step(params, state, trajectory)
        calls += 1
    jax.block_until_ready((state, obs.images))
    return batch * calls / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batches", default="1,8,32,128")
    parser.add_argument("--sizes", default="64,128")
    parser.add_argument("--seconds", type=float, default=3.0)
    parser.add_argument("--distinct", type=int, default=4, help="distinct generated episodes")
    parser.add_argument("--task", default="socialnav", choices=env.TASKS)
    args = parser.parse_args()
    batches = [int(b) for b in args.batches.split(",")]
    sizes = [int(s) for s in args.sizes.split(",")]
    print(f"devices: {jax.devices()}")
    rows = []
    for batch in batches:
        physics_cfg = env.EnvConfig(task=args.task, render=False)
        physics = decisions_per_second(tiled_params(physics_cfg, batch, args.distinct), batch,
                                       args.seconds)
        rows.append((batch, "physics only", physics))
        for size in sizes:
            cfg = dataclasses.replace(physics_cfg, render=True,
                                      camera=render.CameraConfig(height=size, width=size))
            rows.append((batch, f"4x{size}x{size}", decisions_per_second(
                tiled_params(cfg, batch, args.distinct), batch, args.seconds)))
    single = {mode: rate for b, mode, rate in rows if b == batches[0]}
    physics_at = {b: rate for b, mode, rate in rows if mode == "physics only"}
    print(f"\n| batch | mode | decisions/s | vs physics-only (same batch) | vs batch {batches[0]} |")
    print("|---:|---|---:|---:|---:|")
    for batch, mode, rate in rows:
        print(f"| {batch} | {mode} | {rate:,.0f} | {rate / physics_at[batch]:.2f}x | "
              f"{rate / single[mode]:.2f}x |")


if __name__ == "__main__":
    main()
