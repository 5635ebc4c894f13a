"""A learned policy at run time: camera history on the host, input transforms, one compiled act.

``RuntimePolicy`` is the same object whether the act is the model applied to a checkpoint's
params (``policy.checkpoint``) or a deserialized ``jax.export`` function (``policy.bundle``): the
act is stateless, ``(inputs) -> (B, N, 3) trajectory`` in metres / radians, and the history it
needs is kept here, outside it.
"""
from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from urbanvla_jax.policy import transforms
from urbanvla_jax.policy.transforms import CameraHistory, InputSpec
from urbanvla_jax.text.tokenizer import Tokenizer


class RuntimePolicy:
    """The ``Policy`` protocol around a stateless compiled act.

    Args:
      spec: how inputs are built (stored with the run or bundle).
      tokenizer: the run's tokenizer.
      act: ``inputs -> (B, N, 3)`` egocentric trajectory (x m, y m, yaw rad); ``inputs`` as
        ``policy.transforms.policy_inputs``.
      batch_size: the act's fixed batch (an exported function), or None for any batch. A smaller
        batch is padded with copies of its first row, a larger one is split.
      source: what the act is, JSON-able (``kind`` "bundle" or "checkpoint", its path, run and
        step); the policy server reports it in its metadata. Empty when not told.

    ``timings`` holds the seconds of the last call's stages: ``inputs`` (history, resize,
    roadbook, tokens) and ``compute`` (the act, until its result is on the host).

    Episodes of the batch that are over can be ``retire``d: a call then builds inputs and computes
    the act for the others only, on a batch padded to the next power of two (at most the whole
    batch, so an act that takes any batch compiles at most 1 + log2 B shapes), and answers the
    retired ones all-zero trajectories (stand still). What the others get does not depend on it
    beyond the act's float rounding at another batch size.
    """

    def __init__(self, spec: InputSpec, tokenizer: Tokenizer, act: Callable[[dict], np.ndarray], *,
                 batch_size: int | None = None, source: dict | None = None):
        self.spec, self.tokenizer, self.act = spec, tokenizer, act
        self.batch_size = batch_size
        self.source: dict = dict(source or {})
        self.history = CameraHistory(spec)
        self.retired = np.zeros((0,), bool)
        self.timings: dict[str, float] = {}

    def reset(self, batch_size: int) -> None:
        """Forgets the camera history (new episodes in all ``batch_size`` slots, none retired)."""
        self.history.reset(batch_size)
        self.retired = np.zeros((batch_size,), bool)

    def retire(self, over) -> None:
        """Marks the episodes where ``over`` (B,) bool is true as over until the next ``reset``:
        they get no more compute and all-zero trajectories."""
        over = np.asarray(over, bool)
        if over.shape != self.retired.shape:
            raise ValueError(f"retire: expected ({len(self.retired)},) bool, one per episode of the batch "
                             f"(reset({len(self.retired)})), got {over.shape}")
        self.retired = self.retired | over

    def inputs(self, observation, rows=None) -> dict[str, np.ndarray]:
        """Model inputs for a batched observation, of ``rows`` (None: all; advances the camera history)."""
        return transforms.decision_inputs(self.spec, self.tokenizer, self.history, observation, rows=rows)

    def __call__(self, observation) -> np.ndarray:
        """(B, N, 3) float32 egocentric trajectory for a batched observation."""
        start = time.perf_counter()
        active = None if not self.retired.any() else np.flatnonzero(~self.retired)
        inputs = self.inputs(observation, active)
        built = time.perf_counter()
        if active is None:
            trajectory = self.run(inputs)
        else:
            trajectory = np.zeros((len(self.retired), self.spec.num_waypoints, 3), np.float32)
            if len(active):
                trajectory[active] = self.run(inputs, pad_to=_bucket(len(active), len(self.retired)))
        self.timings = {"inputs": built - start, "compute": time.perf_counter() - built}
        return trajectory

    def run(self, inputs: dict[str, np.ndarray], pad_to: int | None = None) -> np.ndarray:
        """(B, N, 3) trajectories of stacked model inputs (any B; the act's batch is padded or split;
        an act that takes any batch gets one of at least ``pad_to`` rows)."""
        b = self.batch_size or pad_to
        rows = len(inputs["images"])
        if b is None or rows == b:
            return np.asarray(self.act(inputs), np.float32)
        parts = []
        for start in range(0, rows, b):
            chunk = {k: v[start:start + b] for k, v in inputs.items()}
            n = len(chunk["images"])
            if n < b:
                chunk = {k: np.concatenate([v, np.repeat(v[:1], b - n, axis=0)]) for k, v in chunk.items()}
            parts.append(np.asarray(self.act(chunk), np.float32)[:n])
        return np.concatenate(parts)


def _bucket(rows: int, batch: int) -> int:
    """The act's batch for ``rows`` of a ``batch``: the next power of two, at most ``batch``."""
    return min(batch, 1 << max(rows - 1, 0).bit_length())
