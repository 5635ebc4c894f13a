"""What recording a drive costs the robot loop: encoding one decision's frames, and the time
``Recorder.add`` keeps the loop (the writing runs in the recorder's thread).

    python bench/record_frames.py [--decisions 20] [--cameras 4]

Per camera resolution and codec: ms to encode one decision's frames (``data.episodes.encode_image``),
bytes per decision, and, over a recording of ``--decisions`` decisions into a temporary folder,
the ms per decision until all is on disk (the baseline: what a loop that wrote its own steps
would spend) against the ms the loop spends in ``Recorder.add``. The frames are a smooth random
field with sharp edges, a stand-in for street scenes (a flat simulator render would flatter PNG).
"""
from __future__ import annotations

import argparse
import math
import tempfile
import time

import cv2
import numpy as np

from urbanvla_jax.data import episodes as E
from urbanvla_jax.serving import recording
from urbanvla_jax.serving.recording import Decision, Recorder
from urbanvla_jax.serving.sensors import Reading

SIZES = {"64x64": (64, 64), "480p": (480, 640), "1080p": (1080, 1920)}


def frames(size: tuple[int, int], cameras: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    h, w = size
    coarse = rng.integers(0, 256, (max(h // 24, 2), max(w // 24, 2), 3)).astype(np.uint8)
    smooth = cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
    edges = (rng.integers(0, 4, (max(h // 60, 1), max(w // 60, 1), 1)) * 40).astype(np.uint8)
    blocks = cv2.resize(edges, (w, h), interpolation=cv2.INTER_NEAREST)[..., None]
    return np.stack([np.clip(smooth.astype(np.int32) + blocks - 60, 0, 255).astype(np.uint8)] * cameras)


def encode_ms(images: np.ndarray, codec: str, repeats: int = 3) -> tuple[float, int]:
    best, size = math.inf, 0
    for _ in range(repeats):
        start = time.perf_counter()
        encoded = [E.encode_image(im, codec) for im in images]
        best = min(best, time.perf_counter() - start)
        size = sum(len(e) if isinstance(e, bytes) else e.nbytes for e in encoded)
    return 1e3 * best, size


def loop_ms(images: np.ndarray, codec: str, decisions: int) -> tuple[float, float]:
    """(ms per decision in ``Recorder.add``, ms per decision until everything is on disk)."""
    c, h, w, _ = images.shape
    info = recording.dataset_info(image_shapes=[(h, w)] * c, azimuths=np.linspace(0, 2 * np.pi, c, endpoint=False),
                                  hfov_deg=[90.0] * c, period_s=0.5, num_waypoints=8, image_codec=codec)
    route = np.array([[0.0, 0.0], [0.0, 100.0]])
    with tempfile.TemporaryDirectory() as root:
        recorder = Recorder(root, info, max_queued=decisions + 1)
        recorder.begin(route)
        start, in_add = time.perf_counter(), 0.0
        for t in range(decisions):
            reading = Reading(images.copy(), np.full(c, 0.5 * t), np.array([0.0, 0.5 * t, math.pi / 2]), 0.5 * t,
                              route)
            decision = Decision(t, 0.5 * t, np.zeros((8, 3), np.float32), None)
            before = time.perf_counter()
            recorder.add(reading, decision)
            in_add += time.perf_counter() - before
        recorder.end(terminal=False, reason="bench")
        recorder.close()
        total = time.perf_counter() - start
    return 1e3 * in_add / decisions, 1e3 * total / decisions


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--decisions", type=int, default=20)
    parser.add_argument("--cameras", type=int, default=4)
    args = parser.parse_args()
    print("| frames | codec | encode ms / decision | KB / decision | written ms / decision (a loop that writes) "
          "| Recorder.add ms (the loop) | ratio |")
    print("|---|---|---:|---:|---:|---:|---:|")
    for name, size in SIZES.items():
        images = frames(size, args.cameras, seed=0)
        for codec in ("raw", "png", "jpeg"):
            ms, nbytes = encode_ms(images, codec)
            add_ms, written_ms = loop_ms(images, codec, args.decisions)
            print(f"| {args.cameras} x {name} | {codec} | {ms:.1f} | {nbytes / 1e3:.0f} | {written_ms:.1f} | "
                  f"{add_ms:.2f} | {written_ms / max(add_ms, 1e-6):.0f}x |")

if __name__ == "__main__":
    main()
