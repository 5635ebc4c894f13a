"""SFT train-step throughput and model FLOP utilisation for a preset on this machine.

    python bench/train_step.py [--preset small] [--batch 16] [--steps 10] [--compare REV]
    python bench/train_step.py --preset navfom7b --llm-layers 4 --vision-layers 4 --dtype bfloat16 \
        --batch 8 --steps 5      # on one accelerator: the 7B's layers at reduced depth
    python bench/train_step.py --freeze '^visual/encoder/' --compare REV   # frozen ViTs
    python bench/train_step.py --preset navfom7b --flops-only [--compare REV]  # FLOPs from shapes

Prints steps/s and samples/s of the jitted, donated SFT step (synthetic batches of the
preset's shapes: 3/4 navigation, 1/4 VideoQA; instructions of the config's ``data.max_tokens``
(its instruction form's length) and VideoQA samples of ``data.videoqa_max_tokens``, unless
``--tokens`` sets the navigation length), the FLOPs of one step and of one sample from XLA's cost
analysis, and the model FLOP utilisation: achieved FLOP/s over the peak FLOP/s of a large
float32 matmul measured in the same process (the baseline). ``--compare REV`` times git
revision REV (checked out in a temporary worktree) and this checkout alternately, each run in
its own process on the same machine, and prints both and the speed-up.

XLA's cost analysis counts a while-loop body once, and the decoder and ViT layers are an
``nn.scan``; the FLOPs are therefore read from the step's jaxpr re-traced with every scan
unrolled (same ops, no loops), then lowered and cost-analysed by XLA.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np
from jax.extend import core as jex_core

from urbanvla_jax.models import presets
from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import flops, loop, recipe, sft


def synthetic_batch(model, navigation: int, videoqa: int, num_tokens: int, videoqa_tokens: int,
                    seed: int = 0) -> dict:
    """Random SFT batch of the model's shapes, instructions of ``num_tokens`` and VideoQA samples of
    ``videoqa_tokens`` (values do not matter for timing)."""
    rng = np.random.default_rng(seed)
    t, c = model.max_frames, model.num_cameras
    h, w = model.image_size

    def part(b, cams, num_tokens, extra):
        out = {
            "images": rng.integers(0, 256, (b, t, cams, h, w, 3), dtype=np.uint8),
            "frame_mask": np.ones((b, t), bool),
            "frame_time": np.tile(-0.5 * np.arange(t - 1, -1, -1, dtype=np.float32), (b, 1)),
            "azimuth": np.zeros((b, cams), np.float32),
            "camera_mask": np.ones((b, cams), bool),
            "tokens": rng.integers(3, model.llm.vocab_size, (b, num_tokens)).astype(np.int32),
            "token_mask": np.ones((b, num_tokens), bool),
        }
        out.update(extra(b))
        return out

    batch = {"navigation": part(navigation, c, num_tokens, lambda b: {
        "trajectory": rng.normal(size=(b, model.num_waypoints, 3)).astype(np.float32),
        "roadbook": rng.normal(0.0, 10.0, (b, model.roadbook_waypoints, 2)).astype(np.float32)})}
    if videoqa:
        batch["videoqa"] = part(videoqa, 1, videoqa_tokens, lambda b: {"loss_mask": np.ones((b, videoqa_tokens), bool)})
    return batch


def _eval_unrolled(jaxpr, consts, *args):
    """Evaluates a jaxpr with every ``scan`` run as a Python loop (and calls inlined)."""
    env = {}

    def read(v):
        return v.val if isinstance(v, jex_core.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts):
        env[v] = x
    for v, x in zip(jaxpr.invars, args):
        env[v] = x
    for eqn in jaxpr.eqns:
        invals = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name == "scan":
            outs = _scan_unrolled(eqn.params, invals)
        elif name in ("pjit", "jit", "closed_call", "core_call"):
            inner = eqn.params["jaxpr"] if "jaxpr" in eqn.params else eqn.params["call_jaxpr"]
            outs = _eval_unrolled(inner.jaxpr, inner.consts, *invals)
        elif name in ("checkpoint", "remat"):
            outs = _eval_unrolled(eqn.params["jaxpr"], (), *invals)
        else:
            with eqn.ctx.manager:
                outs = eqn.primitive.bind(*invals, **eqn.primitive.get_bind_params(eqn.params))
            if not eqn.primitive.multiple_results:
                outs = [outs]
        for v, x in zip(eqn.outvars, outs):
            env[v] = x
    return [read(v) for v in jaxpr.outvars]


def _scan_unrolled(params, invals):
    body, length = params["jaxpr"], params["length"]
    n_consts, n_carry = params["num_consts"], params["num_carry"]
    consts, carry, xs = invals[:n_consts], invals[n_consts:n_consts + n_carry], invals[n_consts + n_carry:]
    ys = [None] * length
    order = range(length - 1, -1, -1) if params["reverse"] else range(length)
    for i in order:
        outs = _eval_unrolled(body.jaxpr, body.consts, *consts, *carry, *[x[i] for x in xs])
        carry, ys[i] = outs[:n_carry], outs[n_carry:]
    stacked = [jnp.stack([y[k] for y in ys]) for k in range(len(ys[0]))] if ys and ys[0] else []
    return list(carry) + stacked


def step_flops(fn, *args) -> float:
    """XLA cost-analysis FLOPs of ``fn(*args)`` with all scans unrolled."""
    closed = jax.make_jaxpr(fn)(*args)
    flat_args = jax.tree.leaves(args)
    unrolled = jax.jit(lambda *a: _eval_unrolled(closed.jaxpr, closed.consts, *a))
    return float(unrolled.lower(*flat_args).cost_analysis()["flops"])


def matmul_peak(n: int = 2048, repeats: int = 20, dtype: str = "float32") -> float:
    """Best FLOP/s of an n x n matmul in ``dtype`` (the machine's practical peak)."""
    a = jnp.asarray(np.random.default_rng(0).normal(size=(n, n)), dtype)
    f = jax.jit(lambda x, y: x @ y)
    f(a, a).block_until_ready()
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        f(a, a).block_until_ready()
        best = min(best, time.perf_counter() - start)
    return 2 * n**3 / best


def card_peak() -> float | None:
    """Dense bfloat16 peak FLOP/s of the first device when it is a known accelerator, else None."""
    device = jax.devices()[0]
    if device.platform == "cpu":
        return None
    kind = device.device_kind.lower().replace(" ", "")
    for name in sorted(flops.ACCELERATORS, key=len, reverse=True):
        if name in kind:
            return flops.accelerator(name)[0]
    return None


def _setup(preset: str, batch_size: int, tokens: int, model_overrides=(), freeze=()):
    """(config, navigation and VideoQA samples per batch, model config, task, 1-device mesh,
    state initialiser) of ``preset``'s SFT job at these shapes; ``tokens``: the instruction length
    (0: the config's ``data.max_tokens``); ``freeze``: regexes of params frozen on top of the
    preset's ``optimizer.freeze``."""
    config = config_lib.load_config(f"sft.py:{preset}")
    frozen = (*config.optimizer.freeze, *freeze)
    tokens_override = [("data.max_tokens", str(tokens))] if tokens else []
    config_lib.apply_overrides(config, [("batch_size", str(batch_size)), *tokens_override,
                                        ("optimizer.freeze", repr(frozen)), *model_overrides])
    navigation, videoqa = recipe.split_batch(config)
    task = sft.make_task(config, make_data=lambda: None)
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
    return config, navigation, videoqa, recipe.model_config(config), task, mesh, init


def count_flops(preset: str, batch_size: int, tokens: int, model_overrides=(), freeze=()) -> dict:
    """XLA's FLOPs of one SFT step lowered from shapes alone (nothing is allocated, compiled or
    run, so any preset fits), next to the dry run's model-FLOP count of the same step."""
    config, navigation, videoqa, model, task, mesh, init = _setup(preset, batch_size, tokens, model_overrides, freeze)
    state = jax.eval_shape(init, jax.random.key(0))
    batch = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype),
                         synthetic_batch(model, navigation, videoqa, config.data.max_tokens,
                                         config.data.videoqa_max_tokens))
    with mesh_lib.use_mesh(mesh):
        flops_per_step = step_flops(task.step, state, batch)
    return {"preset": preset, "batch": batch_size, "navigation": navigation, "videoqa": videoqa,
            "llm_layers": model.llm.num_layers, "vision_layers": model.vision.dinov2.num_layers,
            "frozen": list(config.optimizer.freeze), "flops_per_step": flops_per_step,
            "flops_per_sample": round(flops_per_step / batch_size),
            "dry_run_flops_per_step": task.flops_per_sample * batch_size}


def measure(preset: str, batch_size: int, steps: int, tokens: int, model_overrides=(), freeze=()) -> dict:
    """Times ``steps`` jitted SFT steps after one compiling step; MFU against the matmul peak.

    The peak (a matmul in the step's compute dtype; 2048² on a CPU, 8192² on an accelerator) is
    measured before and after the steps and the better one is kept, so a burst of load from
    elsewhere during one of them does not inflate the utilisation. On a known accelerator the
    MFU against the card's dense bfloat16 peak is reported as well.
    """
    config, navigation, videoqa, model, task, mesh, init = _setup(preset, batch_size, tokens, model_overrides, freeze)
    state = init(jax.random.key(0))
    batch = jax.device_put(synthetic_batch(model, navigation, videoqa, config.data.max_tokens,
                                           config.data.videoqa_max_tokens))
    card = card_peak()
    peak_args = dict(n=2048 if card is None else 8192, dtype=model.llm.dtype)
    peak = matmul_peak(**peak_args)
    with mesh_lib.use_mesh(mesh):
        step = jax.jit(task.step, donate_argnums=0)
        start = time.perf_counter()
        state, metrics = step(state, batch)
        jax.block_until_ready(metrics)
        compile_s = time.perf_counter() - start
        flops_per_step = step_flops(task.step, state, batch)
        times = []
        for _ in range(steps):
            start = time.perf_counter()
            state, metrics = step(state, batch)
            jax.block_until_ready(metrics)
            times.append(time.perf_counter() - start)
    peak = max(peak, matmul_peak(**peak_args))
    step_s = float(np.median(times))
    result = {
        "preset": preset, "batch": batch_size, "navigation": navigation, "videoqa": videoqa,
        "instruction": config.data.get("instruction", "roadbook"), "max_tokens": config.data.max_tokens,
        "videoqa_max_tokens": config.data.videoqa_max_tokens,
        "tokens_per_sample": recipe.tokens_per_sample(model, config.data.max_tokens), "devices": jax.device_count(),
        "compile_plus_first_step_s": round(compile_s, 2), "step_s_median": round(step_s, 4),
        "steps_per_s": round(1 / step_s, 3), "samples_per_s": round(batch_size / step_s, 2),
        "navigation_samples_per_s": round(navigation / step_s, 2),
        "flops_per_step": flops_per_step, "flops_per_sample": round(flops_per_step / batch_size),
        "achieved_gflops": round(flops_per_step / step_s / 1e9, 2),
        "matmul_peak_gflops": round(peak / 1e9, 2), "mfu_vs_matmul_peak": round(flops_per_step / step_s / peak, 3),
        "llm_layers": model.llm.num_layers, "vision_layers": model.vision.dinov2.num_layers,
        "dtype": model.llm.dtype, "frozen": list(config.optimizer.freeze), "device": jax.devices()[0].device_kind,
    }
    if card is not None:
        result["mfu_vs_card_bf16_peak"] = round(flops_per_step / step_s / card, 3)
    return result


def model_overrides(args) -> list[tuple[str, str]]:
    """Config overrides of the depth and dtype arguments (only those given, so that ``--compare``
    also works against revisions older than these config keys)."""
    overrides = [("model.llm_layers", str(args.llm_layers))] if args.llm_layers else []
    overrides += [("model.vision_layers", str(args.vision_layers))] if args.vision_layers else []
    return overrides + ([("model.dtype", args.dtype)] if args.dtype else [])


def _measure_in(root: pathlib.Path, args) -> dict:
    """``measure`` in a child process that imports the package (and configs) from ``root``."""
    command = [sys.executable, __file__, "--preset", args.preset, "--batch", str(args.batch),
               "--steps", str(args.steps), "--llm-layers", str(args.llm_layers),
               "--vision-layers", str(args.vision_layers), "--dtype", args.dtype]
    command += ["--tokens", str(args.tokens)] if args.tokens else []   # each side's own config otherwise
    command += [f"--freeze={pattern}" for pattern in args.freeze] + (["--flops-only"] if args.flops_only else [])
    env = dict(os.environ, PYTHONPATH=str(root))
    out = subprocess.run(command, cwd=root, env=env, check=True, capture_output=True, text=True)
    return json.loads(out.stdout)


def compare(revision: str, args) -> dict:
    """Old (``revision``, from a temporary git worktree) versus new (this checkout) step time.

    The two alternate for ``args.rounds`` rounds, each in a fresh process, so slow drifts of
    the machine's speed hit both; each side reports its median step over the rounds, and
    ``speedup`` is old step time over new.
    """
    repo = pathlib.Path(__file__).resolve().parent.parent
    if args.rounds < 1:
        raise SystemExit(f"--rounds: expected >= 1, got {args.rounds}")
    known = subprocess.run(["git", "-C", str(repo), "rev-parse", "--verify", "--quiet", f"{revision}^{{commit}}"],
                           capture_output=True, text=True)
    if known.returncode != 0:
        raise SystemExit(f"--compare: {revision!r} is not a commit of the repository at {repo}")
    results = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as scratch:
        worktree = pathlib.Path(scratch) / "old"
        subprocess.run(["git", "-C", str(repo), "worktree", "add", "--detach", "--quiet", str(worktree),
                        revision], check=True)
        try:
            for _ in range(args.rounds):
                for side, root in (("old", worktree), ("new", repo)):
                    results[side].append(_measure_in(root, args))
        finally:
            subprocess.run(["git", "-C", str(repo), "worktree", "remove", "--force", str(worktree)], check=True)
    summary = {"revision": revision, "rounds": args.rounds}
    keys = ("flops_per_step",) if args.flops_only else (
        "step_s_median", "samples_per_s", "navigation_samples_per_s", "flops_per_step", "flops_per_sample",
        "matmul_peak_gflops", "mfu_vs_matmul_peak")
    for side, runs in results.items():
        summary[side] = {key: round(float(np.median([run[key] for run in runs])), 4) for key in keys}
    if args.flops_only:
        summary["flops_ratio"] = round(summary["old"]["flops_per_step"] / summary["new"]["flops_per_step"], 3)
    else:
        summary["speedup"] = round(summary["old"]["step_s_median"] / summary["new"]["step_s_median"], 3)
    return summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="small", choices=sorted(presets.PRESETS))
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--tokens", type=int, default=0,
                        help="instruction tokens L of the navigation samples (0: the config's data.max_tokens)")
    parser.add_argument("--llm-layers", type=int, default=0, help="decoder depth (0: the preset's)")
    parser.add_argument("--vision-layers", type=int, default=0, help="depth of each ViT (0: the preset's)")
    parser.add_argument("--dtype", default="", help="compute dtype (empty: the preset's), e.g. bfloat16")
    parser.add_argument("--freeze", action="append", default=[], metavar="REGEX",
                        help="also freeze the params whose path matches (repeatable)")
    parser.add_argument("--flops-only", action="store_true",
                        help="only count the step's FLOPs, lowered from shapes (any preset, no memory)")
    parser.add_argument("--compare", metavar="REV", default="",
                        help="also time git revision REV, alternating with this checkout")
    parser.add_argument("--rounds", type=int, default=2, help="alternations with --compare")
    args = parser.parse_args()
    if args.compare:
        print(json.dumps(compare(args.compare, args), indent=1))
    elif args.flops_only:
        print(json.dumps(count_flops(args.preset, args.batch, args.tokens, model_overrides(args), args.freeze),
                         indent=1))
    else:
        print(json.dumps(measure(args.preset, args.batch, args.steps, args.tokens, model_overrides(args),
                                 args.freeze), indent=1))


if __name__ == "__main__":
    main()
