"""Extra cost of an IQL step over an SFT step, measured in the same process.

    python bench/iql_step.py [--preset small] [--batch 8] [--steps 5]

Both steps are jitted and donated and see batches of the same shapes (navigation only, no
VideoQA): the SFT step runs one navigation forward + backward; the IQL step runs the
navigation forward for s and s' (the s' pass only feeds V(s')), the twin Q, target Q and V
heads, and one backward through the policy. Prints each step's median time and the ratio.
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import numpy as np
from train_step import synthetic_batch

from urbanvla_jax.models import presets
from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, recipe, rft, sft


def time_step(task, batch, steps: int) -> tuple[float, float]:
    """(compile + first step seconds, median step seconds) of ``task.step`` on ``batch``."""
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
    state = init(jax.random.key(0))
    step = jax.jit(task.step, donate_argnums=0)
    start = time.perf_counter()
    state, metrics = step(state, batch)
    jax.block_until_ready(metrics)
    compile_s = time.perf_counter() - start
    times = []
    for _ in range(steps):
        start = time.perf_counter()
        state, metrics = step(state, batch)
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    return compile_s, float(np.median(times))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", choices=sorted(presets.PRESETS))
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--tokens", type=int, default=0, help="instruction tokens L (0: the config's data.max_tokens)")
    args = parser.parse_args()
    sft_config = config_lib.load_config(f"sft.py:{args.preset}")
    tokens = args.tokens or sft_config.data.max_tokens
    overrides = [("batch_size", str(args.batch)), ("data.max_tokens", str(tokens)),
                 ("loss.videoqa_ratio", "0.0"), ("init_from", "")]
    config_lib.apply_overrides(sft_config, overrides[:3])
    rft_config = config_lib.load_config(f"rft.py:{args.preset}")
    config_lib.apply_overrides(rft_config, overrides)
    model = recipe.model_config(sft_config)
    navigation = synthetic_batch(model, args.batch, 0, tokens, 0)["navigation"]
    rng = np.random.default_rng(1)
    transition = {**navigation, **{f"next_{k}": v for k, v in navigation.items() if k != "trajectory"}}
    transition["action"] = transition.pop("trajectory")
    transition["reward"] = rng.normal(size=args.batch).astype(np.float32)
    transition["done"] = np.zeros(args.batch, bool)

    sft_compile, sft_s = time_step(sft.make_task(sft_config, make_data=lambda: None),
                                   jax.device_put({"navigation": navigation}), args.steps)
    iql_compile, iql_s = time_step(rft.make_task(rft_config, make_data=lambda: None),
                                   jax.device_put(transition), args.steps)
    print(json.dumps({
        "preset": args.preset, "batch": args.batch, "tokens": tokens,
        "sft_step_s": round(sft_s, 4), "iql_step_s": round(iql_s, 4),
        "iql_over_sft": round(iql_s / sft_s, 3),
        "sft_compile_s": round(sft_compile, 1), "iql_compile_s": round(iql_compile, 1),
    }, indent=1))


if __name__ == "__main__":
    main()
