"""Navigation input-pipeline throughput at the `small` preset's shapes, and the episode image codec.

    python bench/pipeline_throughput.py [--data DIR] [--batches 12]

1. Collects (or reuses, with --data) a rendered PointNav dataset: 4 cameras x 64 x 64.
2. Image codec: bytes per step and encode/decode time per step (4 images) for raw, PNG and JPEG
   on those rendered frames; ratios against raw.
3. Pipeline: samples/s of `make_pipeline` (T = 4 frames, C = 4, 64 x 64, batch 16, 160 tokens)
   for SFT with and without HTL and for IQL (two windows per sample); baseline measured in the
   same process: the raw record read rate (read + decode one step record with its 4 images),
   i.e. what a sample costs at the very least is T such reads. The ratio is taken on CPU time
   (work per sample): the baseline is one thread, the pipeline runs 2 read threads.
Wall-clock and process CPU time are both printed (the machine is shared).
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np

from urbanvla_jax.data import collect
from urbanvla_jax.data import episodes as E
from urbanvla_jax.data import pipeline as P
from urbanvla_jax.policy.transforms import InputSpec


def timed(fn, repeats):
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(repeats):
        fn()
    return (time.perf_counter() - wall) / repeats, (time.process_time() - cpu) / repeats


def codec_table(ds: E.Dataset, num_steps: int = 40):
    steps = [s for ep in range(ds.num_episodes) for s in ds.iter_episode(ep)][:num_steps]
    rows = {}
    for codec in E.IMAGE_CODECS:
        encoded = [[E.encode_image(im, codec) for im in s.images] for s in steps]
        size = np.mean([len(E.pack({"images": e})) for e in encoded])
        enc_wall, _ = timed(lambda codec=codec: [[E.encode_image(im, codec) for im in s.images] for s in steps], 3)
        packed = [E.pack({"images": e}) for e in encoded]
        dec_wall, dec_cpu = timed(lambda packed=packed: [[E.decode_image(b) for b in E.unpack(p)["images"]]
                                                         for p in packed], 5)
        error = max(np.abs(np.stack([E.decode_image(b) for b in e]).astype(int) - s.images).max()
                    for e, s in zip(encoded, steps))
        rows[codec] = (size, enc_wall / len(steps) * 1e6, dec_wall / len(steps) * 1e6,
                       dec_cpu / len(steps) * 1e6, error)
    raw = rows["raw"]
    print("\n| codec | bytes/step | vs raw | encode µs/step | decode µs/step (wall) | decode CPU µs/step | "
          "decode vs raw | max abs error |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for codec, (size, enc, dec, dec_cpu, err) in rows.items():
        print(f"| {codec} | {size:,.0f} | {size / raw[0]:.2f}× | {enc:.0f} | {dec:.0f} | {dec_cpu:.0f} | "
              f"{dec / raw[2]:.1f}× | {err} |")


def record_rate(ds: E.Dataset, n: int = 200) -> tuple[float, float]:
    rng = np.random.default_rng(0)
    picks = [(int(e), int(rng.integers(ds.episode_length(int(e))))) for e in rng.integers(ds.num_episodes, size=n)]
    wall, cpu = time.perf_counter(), time.process_time()
    for e, s in picks:
        ds.read_steps(e, [s])
    return n / (time.perf_counter() - wall), n / (time.process_time() - cpu)


def pipeline_rate(config: P.PipelineConfig, batches: int) -> tuple[float, float]:
    it = iter(P.make_pipeline(config))
    next(it)                                   # warm-up: opening files, first prefetch
    wall, cpu = time.perf_counter(), time.process_time()
    for _ in range(batches):
        next(it)
    n = batches * config.batch_size
    return n / (time.perf_counter() - wall), n / (time.process_time() - cpu)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="", help="reuse a collected dataset (else collect 4 episodes)")
    parser.add_argument("--batches", type=int, default=12)
    args = parser.parse_args()
    root = args.data or os.path.join(tempfile.mkdtemp(prefix="pipeline_bench_"), "pointnav")
    if not os.path.exists(os.path.join(root, E.MANIFEST)):
        start = time.perf_counter()
        collect.collect(collect.CollectConfig(task="pointnav", split="train", episodes=4, out=root,
                                              batch_size=4, image_size=64, max_steps=40), progress=False)
        print(f"collected {root} in {time.perf_counter() - start:.0f} s")
    ds = E.open_dataset(root)
    print(f"dataset: {ds.num_episodes} episodes, {ds.manifest['num_steps']} steps, "
          f"{len(ds.info.cameras)} cameras {ds.info.cameras[0].height}x{ds.info.cameras[0].width}, "
          f"codec {ds.info.image_codec}; load average {os.getloadavg()[0]:.1f}")
    codec_table(ds)

    base_wall, base_cpu = record_rate(ds)
    print(f"\nbaseline: raw record read rate {base_wall:.0f} records/s wall, {base_cpu:.0f} records/s CPU")
    spec = InputSpec(num_frames=4, frame_stride=1, decision_dt_s=ds.info.decision_dt_s, image_size=(64, 64),
                     azimuths=tuple(c.azimuth for c in ds.info.cameras), num_cameras=4, max_tokens=160,
                     roadbook_horizon_m=40.0, roadbook_step_m=2.0, roadbook_token=True, num_waypoints=8,
                     trajectory_scale=tuple(ds.manifest["statistics"]["trajectory_scale"]))
    small = dict(inputs=spec, datasets=((root, 1.0),), batch_size=16, read_threads=2, prefetch_buffer=32)
    print("\n| pipeline (small: B 16, T 4, C 4, 64x64, L 160) | samples/s wall | samples/s CPU | "
          "vs record reads (CPU) |")
    print("|---|---:|---:|---:|")
    for name, extra in (("SFT, nav-app route", dict(htl_probability=0.0)),
                        ("SFT, HTL p = 0.5", dict(htl_probability=0.5)),
                        ("IQL (s and s'), HTL p = 0.5", dict(htl_probability=0.5, mode="iql"))):
        wall, cpu = pipeline_rate(P.PipelineConfig(**small, **extra), args.batches)
        print(f"| {name} | {wall:.1f} | {cpu:.1f} | {cpu / base_cpu:.3f}× |")


if __name__ == "__main__":
    main()
