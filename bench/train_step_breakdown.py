"""Where the SFT step's time goes: FLOP/s of its parts against the matmul peak, same process.

    python bench/train_step_breakdown.py [--preset small] [--trace DIR]

Each part is jitted alone on the preset's shapes (synthetic batch as in ``train_step.py``):
one decoder MLP projection as a plain matmul, the SFT loss forward and forward + backward,
the decoder alone (with the preset's layer layout, and with the layers as a loop:
``unroll_layers=False``), the vision encoders on the navigation images, and one decoder
layer's causal attention (the part a kernel that skips the masked half would shrink). FLOPs come from
XLA's cost analysis with scans unrolled (``train_step.step_flops``); the baseline is
``train_step.matmul_peak``. ``--trace`` also writes a ``jax.profiler`` trace of two full train
steps (view it with xprof / TensorBoard; set ``XLA_FLAGS=--xla_cpu_enable_xprof_traceme=true``
on CPU for per-op events).
"""
from __future__ import annotations

import argparse
import dataclasses
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
from train_step import matmul_peak, step_flops, synthetic_batch

from urbanvla_jax.models import ops, presets, qwen2
from urbanvla_jax.models.urbanvla import UrbanVLA, init_params
from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, recipe, sft


def best_time(fn, *args, repeats: int = 5) -> float:
    """Best wall time (s) of ``fn(*args)`` after one warm-up call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", choices=sorted(presets.PRESETS))
    parser.add_argument("--tokens", type=int, default=0, help="instruction tokens L (0: the config's data.max_tokens)")
    parser.add_argument("--trace", default="", help="write a jax.profiler trace of two train steps here")
    args = parser.parse_args()

    config = config_lib.load_config(f"sft.py:{args.preset}")
    if args.tokens:
        config_lib.apply_overrides(config, [("data.max_tokens", str(args.tokens))])
    instruction_tokens = config.data.max_tokens
    navigation, videoqa = recipe.split_batch(config)
    model_cfg = recipe.model_config(config)
    model = UrbanVLA(model_cfg)
    batch = jax.device_put(synthetic_batch(model_cfg, navigation, videoqa, instruction_tokens,
                                           config.data.videoqa_max_tokens))
    params = nn.unbox(jax.jit(lambda rng: init_params(model, rng))(jax.random.key(0)))

    width, mlp = model_cfg.llm.hidden_size, model_cfg.llm.intermediate_size
    length = recipe.tokens_per_sample(model_cfg, instruction_tokens)
    tokens = config.batch_size * length
    llm = qwen2.Qwen2Model(model_cfg.llm)
    embeds = jnp.full((config.batch_size, length, width), 0.1, jnp.float32)
    mask = jnp.ones(embeds.shape[:2], bool)
    llm_params = nn.unbox(llm.init(jax.random.key(0), embeds, mask)["params"])

    def loss(p, b):
        return sft.sft_loss(p, model, b, beta=config.loss.beta)[0]

    def decoder(p, x):
        return jnp.sum(llm.apply({"params": p}, x, mask).last_hidden_state ** 2)

    def vision(p, b):
        nav = b["navigation"]
        visual, _ = model.apply({"params": p}, nav["images"], nav["frame_time"], nav["azimuth"],
                                method=lambda m, *a: m.visual(*a))
        return jnp.sum(visual ** 2)

    looped = qwen2.Qwen2Model(dataclasses.replace(model_cfg.llm, unroll_layers=False))

    def decoder_looped(p, x):
        return jnp.sum(looped.apply({"params": p}, x, mask).last_hidden_state ** 2)

    heads, kv_heads = model_cfg.llm.num_heads, model_cfg.llm.num_kv_heads
    head_dim = width // heads
    causal = jnp.tril(jnp.ones((length, length), bool))[None, None, None]

    def attention(q, k, v):
        """One layer's scores, causal softmax and values: what skipping the masked half could save."""
        return jnp.sum(ops.attention(q, k, v, causal) ** 2)

    qkv = (jnp.full((config.batch_size, length, heads, head_dim), 0.1),
           *(jnp.full((config.batch_size, length, kv_heads, head_dim), 0.1),) * 2)
    decoder_grad = jax.grad(decoder, argnums=(0, 1))
    ones = (jnp.ones((tokens, width)), jnp.ones((width, mlp)))
    parts = [
        (f"matmul {tokens}x{width} @ {width}x{mlp} (one MLP projection)", lambda a, b: a @ b, ones),
        ("SFT loss, forward", loss, (params, batch)),
        ("SFT loss, forward + backward", jax.grad(loss), (params, batch)),
        (f"decoder ({config.batch_size} x {length} tokens), forward", decoder, (llm_params, embeds)),
        ("decoder, forward + backward", decoder_grad, (llm_params, embeds)),
        ("decoder, forward + backward, layers as a loop", jax.grad(decoder_looped, argnums=(0, 1)),
         (llm_params, embeds)),
        (f"vision encoders ({navigation} navigation samples), forward + backward", jax.grad(vision), (params, batch)),
        (f"attention of one decoder layer ({length} tokens, causal), forward + backward",
         jax.grad(attention, argnums=(0, 1, 2)), qkv),
    ]
    peak = matmul_peak()
    print(f"matmul peak (2048^2, same process): {peak / 1e9:.1f} GFLOP/s")
    print(f"{'part':70s} {'ms':>8s} {'GFLOP':>8s} {'GFLOP/s':>8s} {'of peak':>8s}")
    for name, fn, fn_args in parts:
        seconds = best_time(jax.jit(fn), *fn_args)
        flops = step_flops(fn, *fn_args)
        print(f"{name:70s} {seconds * 1e3:8.1f} {flops / 1e9:8.2f} {flops / seconds / 1e9:8.1f} "
              f"{flops / seconds / peak:8.3f}", flush=True)

    if args.trace:
        task = sft.make_task(config, make_data=lambda: None)
        mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
        init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
        state = init(jax.random.key(0))
        with mesh_lib.use_mesh(mesh):
            step = jax.jit(task.step, donate_argnums=0)
            state, metrics = step(state, batch)
            jax.block_until_ready(metrics)
            jax.profiler.start_trace(args.trace)
            for _ in range(2):
                state, metrics = step(state, batch)
                jax.block_until_ready(metrics)
            jax.profiler.stop_trace()
        print(f"trace of two train steps in {args.trace}")


if __name__ == "__main__":
    main()
