"""Per-decision latency of a deployed policy: checkpoint (jit) against exported bundle, same run.

    python bench/policy_latency.py [--config configs/sft.py:small] [--batches 1,8] [--decisions 60] \\
        [--dtype float32|bfloat16] [--platform cpu|cuda|tpu]

A run with random params of the config's model is written to a temporary workdir as the trainer
writes it (latency does not depend on the weights' values), exported once per batch size, and
both policies drive the same simulator observations (PointNav test, nav-app routes). Per
decision: the whole act (what a robot waits for), its input building (camera history, resize,
roadbook, tokens) and its compiled call (until the trajectory is on the host), p50 and p99 over
``--decisions`` calls after 3 warm-up calls. ``decisions/s`` is B / p50 of the whole act (B
episodes decide per call).
On a GPU, ``--config configs/sft.py:navfom7b --dtype bfloat16 --platform cuda`` times the 7B bundle.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import jax
import numpy as np
from untrained_run import write_untrained_run

from urbanvla_jax.policy import bundle, checkpoint, export
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.train import config as config_lib

WARMUP = 3


def observations(image_size: int, batch: int):
    """Simulator observations of ``batch`` PointNav test episodes (nav-app routes)."""
    env = env_lib.EnvConfig(task="pointnav", split="test", route_noise="app",
                            camera=render_lib.CameraConfig(height=image_size, width=image_size))
    params = env_lib.make_params(env, list(range(10_000, 10_000 + batch)))
    keys = jax.vmap(jax.random.key)(np.arange(10_000, 10_000 + batch, dtype=np.uint32))
    _, obs = env_lib.batch_reset(jax.device_put(params), keys)
    return jax.tree.map(np.asarray, obs)


def time_policy(policy, observation, decisions: int) -> dict:
    policy.reset(len(observation.images))
    whole, inputs, compute = [], [], []
    for i in range(WARMUP + decisions):
        start = time.perf_counter()
        policy(observation)
        elapsed = time.perf_counter() - start
        if i >= WARMUP:
            whole.append(elapsed)
            inputs.append(policy.timings["inputs"])
            compute.append(policy.timings["compute"])

    def ms(values, q):
        return round(1e3 * float(np.percentile(values, q)), 2)

    return {"act_p50_ms": ms(whole, 50), "act_p99_ms": ms(whole, 99), "inputs_p50_ms": ms(inputs, 50),
            "inputs_p99_ms": ms(inputs, 99), "compute_p50_ms": ms(compute, 50), "compute_p99_ms": ms(compute, 99),
            "decisions_per_s": round(len(observation.images) / float(np.percentile(whole, 50)), 1)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/sft.py:small")
    parser.add_argument("--batches", default="1,8")
    parser.add_argument("--decisions", type=int, default=60)
    parser.add_argument("--dtype", default="float32", choices=export.DTYPES)
    parser.add_argument("--platform", default=bundle.current_platform())
    args = parser.parse_args()
    config = config_lib.load_config(args.config)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        workdir = Path(tmp) / "run"
        write_untrained_run(config, workdir)
        record, params, _ = checkpoint.restore(workdir)
        reference = checkpoint.CheckpointPolicy(record, params)
        for batch in (int(b) for b in args.batches.split(",")):
            observation = observations(record.inputs.image_size[0], batch)
            out = export.export_bundle(Path(tmp) / f"bundle_{batch}", record, params, batch=batch,
                                       dtype=args.dtype, platforms=(args.platform,))
            exported = bundle.load_bundle(out, platform=args.platform)
            policies = (("checkpoint", reference), (f"bundle ({args.dtype})", exported))
            for name, policy in policies:
                rows.append({"policy": name, "batch": batch, **time_policy(policy, observation, args.decisions)})
                print(json.dumps(rows[-1]), flush=True)
    print(f"\n{args.config} on {jax.devices()[0].device_kind} ({jax.device_count()} device(s))")
    print(f"{'policy':<20} {'B':>3} {'act p50':>8} {'act p99':>8} {'inputs p50':>10} {'compute p50':>11} {'dec/s':>7}")
    for r in rows:
        print(f"{r['policy']:<20} {r['batch']:>3} {r['act_p50_ms']:>8} {r['act_p99_ms']:>8} "
              f"{r['inputs_p50_ms']:>10} {r['compute_p50_ms']:>11} {r['decisions_per_s']:>7}")


if __name__ == "__main__":
    main()
