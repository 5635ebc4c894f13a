"""Synthetic SFT batches (real grain iterators) for the training tests.

Values are random but a pure function of the sample index, so every run, device count
and resume sees the same data.
"""
import time

import grain
import numpy as np
import pytest

from urbanvla_jax.models import presets


def navigation_sample(index: int, model, num_tokens: int) -> dict:
    rng = np.random.default_rng(1000 + index)
    t, c = model.max_frames, model.num_cameras
    h, w = model.image_size
    length = int(rng.integers(4, num_tokens + 1))
    return {
        "images": rng.integers(0, 256, (t, c, h, w, 3), dtype=np.uint8),
        "frame_mask": np.arange(t) >= int(rng.integers(0, t)),
        "frame_time": -0.5 * np.arange(t - 1, -1, -1, dtype=np.float32),
        "azimuth": np.linspace(0, 2 * np.pi, c, endpoint=False).astype(np.float32),
        "camera_mask": np.ones((c,), bool),
        "tokens": np.where(np.arange(num_tokens) < length, rng.integers(3, model.llm.vocab_size, num_tokens),
                           0).astype(np.int32),
        "token_mask": np.arange(num_tokens) < length,
        "roadbook": rng.normal(0.0, 10.0, (model.roadbook_waypoints, 2)).astype(np.float32),
        "trajectory": (0.3 * rng.normal(size=(model.num_waypoints, 3))).astype(np.float32),
    }


def videoqa_sample(index: int, model, num_tokens: int) -> dict:
    rng = np.random.default_rng(5000 + index)
    t = model.max_frames
    h, w = model.image_size
    prompt = int(rng.integers(2, num_tokens - 2))
    return {
        "images": rng.integers(0, 256, (t, 1, h, w, 3), dtype=np.uint8),
        "frame_mask": np.ones((t,), bool),
        "frame_time": -1.0 * np.arange(t - 1, -1, -1, dtype=np.float32),
        "azimuth": np.zeros((1,), np.float32),
        "camera_mask": np.ones((1,), bool),
        "tokens": rng.integers(3, model.llm.vocab_size, num_tokens).astype(np.int32),
        "token_mask": np.ones((num_tokens,), bool),
        "loss_mask": np.arange(num_tokens) >= prompt,
    }


def _slowly(batch, delay_s: float):
    time.sleep(delay_s)
    return batch


def _poisoned(sample: dict) -> dict:
    return {**sample, "trajectory": np.full_like(sample["trajectory"], np.nan)}


def synthetic_data(preset: str, navigation: int, videoqa: int, num_tokens: int = 12, size: int = 64,
                   delay_s: float = 0.0, nan_from: int | None = None):
    """Factory of a grain iterator of ``{"navigation", ["videoqa"]}`` batches.

    ``delay_s`` makes each batch take that long (to interrupt a run mid-training). ``nan_from``: the
    navigation samples of this index and later have NaN trajectories (their steps' losses are NaN).
    """
    model = presets.get(preset)

    def navigation_item(i):
        sample = navigation_sample(int(i), model, num_tokens)
        return _poisoned(sample) if nan_from is not None and int(i) >= nan_from else sample

    def make():
        streams = [grain.MapDataset.range(size).map(navigation_item)
                   .repeat().to_iter_dataset().batch(navigation)]
        if videoqa:
            streams.append(grain.MapDataset.range(size).map(lambda i: videoqa_sample(int(i), model, num_tokens))
                           .repeat().to_iter_dataset().batch(videoqa))
        keys = ("navigation", "videoqa")[: len(streams)]
        zipped = grain.experimental.ZipIterDataset(streams).map(lambda parts: dict(zip(keys, parts)))
        if delay_s:
            zipped = zipped.map(lambda b: _slowly(b, delay_s))
        return iter(zipped)

    return make


@pytest.fixture
def make_synthetic_data():
    return synthetic_data
