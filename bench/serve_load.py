"""Concurrent robots at 2 Hz against one policy server on loopback, with in-process inference as the baseline.

    python bench/serve_load.py [--config configs/sft.py:small] [--clients 1,4,16] [--seconds 15] \\
        [--rate-hz 2] [--max-batch 16] [--batch-wait-ms 5]

An untrained run of the config's model (latency does not depend on the weights) is served by
``python -m urbanvla_jax.serve`` in a subprocess. Per client count, that many robots (threads,
each its own connection, simulator observations of its own episode) ask for a trajectory every
1 / rate seconds for ``--seconds``. Reported: p50 / p99 round trip, replies later than one
decision (the robot would have stopped), requests without a reply, and the mean number of
requests per compiled call (the batching factor, from the server's reply field ``batch``).
The baseline is the same policy called in this process at batch 1 (p50 of the whole act).
"""
from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import jax
import numpy as np
from untrained_run import write_untrained_run

from urbanvla_jax.policy import checkpoint
from urbanvla_jax.serving.client import PolicyClient
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.train import config as config_lib


def observations(image_size: int, count: int) -> list[dict]:
    env = env_lib.EnvConfig(task="pointnav", split="test", route_noise="app",
                            camera=render_lib.CameraConfig(height=image_size, width=image_size))
    seeds = list(range(10_000, 10_000 + count))
    params = env_lib.make_params(env, seeds)
    _, obs = env_lib.batch_reset(jax.device_put(params), jax.vmap(jax.random.key)(np.asarray(seeds, np.uint32)))
    obs = jax.tree.map(np.asarray, obs)
    return [{"images": obs.images[b], "gnss_pose": obs.gnss_pose[b], "nav_route": obs.nav_route[b],
             "nav_route_len": obs.nav_route_len[b]} for b in range(count)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def robot(url: str, observation: dict, period: float, until: float, out: list) -> None:
    client = PolicyClient(url, timeout_s=period, backoff_s=(0.05, 0.5))
    next_tick = time.monotonic()
    while next_tick < until:
        start = time.monotonic()
        try:
            client.infer(observation)
            out.append((time.monotonic() - start, client.last_batch, None))
        except (TimeoutError, ConnectionError) as e:
            out.append((time.monotonic() - start, None, type(e).__name__))
        next_tick += period
        time.sleep(max(next_tick - time.monotonic(), 0.0))
    client.close()


def wait_ready(url: str, observation: dict, timeout_s: float = 300.0) -> None:
    """Until the server answers (compiled for batch 1)."""
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            PolicyClient(url, timeout_s=60.0).infer(observation)
            return
        except ConnectionError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.5)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", default="configs/sft.py:small")
    parser.add_argument("--clients", default="1,4,16")
    parser.add_argument("--seconds", type=float, default=15.0)
    parser.add_argument("--rate-hz", type=float, default=2.0)
    parser.add_argument("--max-batch", type=int, default=16)
    parser.add_argument("--batch-wait-ms", type=float, default=5.0)
    args = parser.parse_args()
    counts = [int(c) for c in args.clients.split(",")]
    period = 1.0 / args.rate_hz
    config = config_lib.load_config(args.config)
    with tempfile.TemporaryDirectory() as tmp:
        workdir = write_untrained_run(config, Path(tmp) / "run")
        policy = checkpoint.load_policy(workdir)
        obs = observations(policy.spec.image_size[0], max(counts))
        policy.reset(1)
        local = []
        for i in range(23):
            start = time.perf_counter()
            policy({k: v[None] for k, v in obs[0].items()})
            if i >= 3:
                local.append(time.perf_counter() - start)
        port = free_port()
        url = f"ws://127.0.0.1:{port}"
        server = subprocess.Popen([sys.executable, "-m", "urbanvla_jax.serve", "--policy", f"checkpoint:{workdir}",
                                   "--port", str(port), "--max-batch", str(args.max_batch),
                                   "--batch-wait-ms", str(args.batch_wait_ms)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            wait_ready(url, obs[0])
            rows = []
            for count in counts:
                for warm in range(2):       # a short warm-up pass compiles the batch sizes this load reaches
                    results: list = []
                    until = time.monotonic() + (3.0 if warm == 0 else args.seconds)
                    threads = [threading.Thread(target=robot, args=(url, obs[i], period, until, results))
                               for i in range(count)]
                    for t in threads:
                        t.start()
                    for t in threads:
                        t.join(args.seconds + 30)
                answered = [r for r, _, error in results if error is None]
                batches = [b for _, b, error in results if error is None and b] or [1]
                rows.append({"clients": count, "requests": len(results),
                             "p50_ms": round(1e3 * float(np.percentile(answered, 50)), 1) if answered else None,
                             "p99_ms": round(1e3 * float(np.percentile(answered, 99)), 1) if answered else None,
                             "late": sum(r > period for r in answered),
                             "unanswered": sum(error is not None for _, _, error in results),
                             "batching": round(float(np.mean(batches)), 2)})
                print(rows[-1], flush=True)
        finally:
            server.terminate()
            server.wait(30)
    print(f"\n{args.config}, {args.rate_hz:g} Hz per robot, {args.seconds:g} s per row, on "
          f"{jax.devices()[0].device_kind}; in-process act at batch 1: p50 "
          f"{1e3 * float(np.percentile(local, 50)):.1f} ms")
    print(f"{'clients':>7} {'requests':>8} {'p50 ms':>7} {'p99 ms':>7} {'late':>5} {'unanswered':>10} {'batching':>8}")
    for r in rows:
        print(f"{r['clients']:>7} {r['requests']:>8} {r['p50_ms']!s:>7} {r['p99_ms']!s:>7} {r['late']:>5} "
              f"{r['unanswered']:>10} {r['batching']:>8}")


if __name__ == "__main__":
    main()
