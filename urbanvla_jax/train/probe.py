"""Linear probes of frozen vision features: what an encoder's features say about the scene.

A probe is closed-form ridge regression (``fit_ridge``) from features to targets, fitted on
train-split frames and scored on held-out ones. Its ridge strength is chosen on a held-out fifth
of the fit frames, so the scored frames choose nothing. Three probes read an encoder
(``probe_encoder``):

* walkway geometry (``sim.walkway.GEOMETRY_FIELDS``) from the mean-pooled features of the four
  cameras (``models.perception.pooled_features``): mean absolute errors in metres / radians;
* per-patch depth: log depth from the patch's features, scored as AbsRel of the depth;
* per-patch semantics: least-squares one-vs-all on the patch's class fractions, the argmax
  scored as accuracy against the patch's majority class, and as walkable-vs-not IoU.
"""
from __future__ import annotations

import functools
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.models.perception import pooled_features
from urbanvla_jax.models.vision import DualVisionEncoder, VisionConfig
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import walkway as walkway_lib

RIDGE_STRENGTHS = (1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0)   # times the number of fit rows


def fit_ridge(features, targets, strength: float) -> tuple[np.ndarray, np.ndarray]:
    """Ridge regression ``targets ≈ features @ w + b``, the bias unpenalised.

    Args:
      features: (N, D); targets: (N, T); strength: the penalty ``strength * N * |w|²`` on
        standardised features (so it does not depend on the features' scale or count).
    Returns:
      (w (D, T), b (T,)) in the units of the raw features, float64.
    """
    x = np.asarray(features, np.float64)
    y = np.asarray(targets, np.float64)
    if x.ndim != 2 or y.ndim != 2 or len(x) != len(y) or len(x) < 2:
        raise ValueError(f"features, targets: expected (N, D) and (N, T) with N >= 2, got {x.shape} and {y.shape}")
    mean, std = x.mean(0), x.std(0)
    std = np.where(std > 1e-12, std, 1.0)
    z = (x - mean) / std
    y_mean = y.mean(0)
    gram = z.T @ z + strength * len(z) * np.eye(z.shape[1])
    w = np.linalg.solve(gram, z.T @ (y - y_mean))
    w = w / std[:, None]
    return w, y_mean - mean @ w


def predict(model: tuple[np.ndarray, np.ndarray], features) -> np.ndarray:
    w, b = model
    return np.asarray(features, np.float64) @ w + b


def fit_probe(features, targets, strengths: Sequence[float] = RIDGE_STRENGTHS, seed: int = 0):
    """``fit_ridge`` at the strength with the lowest mean absolute error on a random fifth of the
    rows (fitted on the rest), then refitted on all rows. Returns (model, chosen strength)."""
    x, y = np.asarray(features), np.asarray(targets)
    order = np.random.default_rng(seed).permutation(len(x))
    val, fit = order[: max(1, len(x) // 5)], order[max(1, len(x) // 5):]
    errors = [np.abs(predict(fit_ridge(x[fit], y[fit], s), x[val]) - y[val]).mean() for s in strengths]
    best = float(strengths[int(np.argmin(errors))])
    return fit_ridge(x, y, best), best


@functools.lru_cache
def encoder_fn(vision: VisionConfig):
    """Jitted ``(encoder params, images (N, H, W, 3) uint8) -> (N, Gh, Gw, F)`` patch features (one
    compile per encoder config and image shape, shared by every call)."""
    encoder = DualVisionEncoder(vision)
    return jax.jit(lambda params, images: encoder.apply({"params": params}, images))


def encode(vision: VisionConfig, encoder_params, images, batch: int = 64) -> np.ndarray:
    """Patch features (B, C, Gh, Gw, F) float32 of frames (B, C, H, W, 3) uint8, in batches of frames."""
    fn = encoder_fn(vision)
    b, c = images.shape[:2]
    parts = []
    for start in range(0, b, batch):
        chunk = jnp.asarray(images[start:start + batch])
        feats = fn(encoder_params, chunk.reshape(-1, *chunk.shape[2:]))
        parts.append(np.asarray(feats).reshape(len(chunk), c, *feats.shape[1:]))
    return np.concatenate(parts)


def _walkable(classes: np.ndarray) -> np.ndarray:
    return np.isin(classes, np.asarray(render_lib.WALKABLE_CLASSES))


def walkway_errors(train: dict, heldout: dict) -> tuple[np.ndarray, float]:
    """(absolute errors (N, 6) of the walkway probe on each held-out frame, its ridge strength):
    ridge from the cameras' pooled ``features`` (B, C, Gh, Gw, F) of ``train`` to its ``geometry``."""
    cams = train["features"].shape[1]
    pooled = {name: np.asarray(pooled_features(jnp.asarray(d["features"].reshape(-1, *d["features"].shape[2:])), cams))
              for name, d in (("train", train), ("heldout", heldout))}
    geometry, strength = fit_probe(pooled["train"], train["geometry"])
    return np.abs(predict(geometry, pooled["heldout"]) - heldout["geometry"]), strength


def probe_features(train: dict, heldout: dict) -> dict[str, float]:
    """Probe scores from patch features: ``train`` / ``heldout`` each hold ``features``
    (B, C, Gh, Gw, F) and the frame batch keys of ``data.perception`` (semantic, log_depth,
    geometry). Returns geometry MAEs per field (``<field>_mae``), ``depth_absrel``,
    ``semantic_accuracy``, ``walkable_iou`` and the probes' ridge strengths."""
    out: dict[str, float] = {}
    error, out["geometry_strength"] = walkway_errors(train, heldout)
    out.update({f"{field}_mae": float(e) for field, e in zip(walkway_lib.GEOMETRY_FIELDS, error.mean(0))})
    out["geometry_mean_baseline_lateral_m_mae"] = float(
        np.abs(heldout["geometry"][:, 0] - train["geometry"][:, 0].mean()).mean())
    out["geometry_mean_baseline_heading_rad_mae"] = float(
        np.abs(heldout["geometry"][:, 1] - train["geometry"][:, 1].mean()).mean())

    def patches(d):
        return d["features"].reshape(-1, d["features"].shape[-1])

    depth, out["depth_strength"] = fit_probe(patches(train), train["log_depth"].reshape(-1, 1))
    predicted = np.exp(predict(depth, patches(heldout))[:, 0])
    truth = np.exp(heldout["log_depth"].reshape(-1))
    out["depth_absrel"] = float(np.mean(np.abs(predicted - truth) / truth))
    k = train["semantic"].shape[-1]
    semantic, out["semantic_strength"] = fit_probe(patches(train), train["semantic"].reshape(-1, k))
    guess = predict(semantic, patches(heldout)).argmax(-1)
    majority = heldout["semantic"].reshape(-1, k).argmax(-1)
    out["semantic_accuracy"] = float(np.mean(guess == majority))
    p, t = _walkable(guess), _walkable(majority)
    out["walkable_iou"] = float((p & t).sum() / max((p | t).sum(), 1))
    return out


def probe_encoder(vision: VisionConfig, encoder_params, train: dict, heldout: dict, *,
                  grey: bool = False) -> dict[str, float]:
    """``probe_features`` of an encoder's features on frame batches (``data.perception``); with
    ``grey`` the held-out frames' images are replaced by mid-grey ones (the probe stays fitted on
    the real train frames): what the probe reads without the images."""
    images = heldout["images"]
    if grey:
        images = np.full_like(images, 128)
    train = {**train, "features": encode(vision, encoder_params, train["images"])}
    heldout = {**heldout, "features": encode(vision, encoder_params, images)}
    return probe_features(train, heldout)
