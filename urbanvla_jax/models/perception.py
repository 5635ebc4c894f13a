"""The perception stage's model: UrbanVLA's dual vision encoder with light privileged-label heads.

Trained on simulator frames (``data.perception``) before SFT, it plays the role that NavFoM's
pretrained DINOv2 + SigLIP play in the paper: the encoders learn to see the walkway from the
renderer's labels, then SFT starts from them (``train.pretrained``, ``init.vision``). The heads
are linear so that what they read is in the encoder's features themselves:

* ``semantic_logits``: per patch, ``num_classes`` logits of the classes its pixels show
  (``sim.render.PixelClass``);
* ``log_depth``: per patch, the mean log depth (log metres) of its pixels;
* ``geometry``: per frame, ``num_geometry`` walkway values (``sim.walkway.GEOMETRY_FIELDS``) from
  the mean-pooled features of all cameras together (``pooled_features``).

Params: ``encoder`` (exactly ``visual/encoder`` of UrbanVLA), ``semantic_head``, ``depth_head``,
``geometry_head``.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from urbanvla_jax.models.vision import DualVisionEncoder, VisionConfig


def pooled_features(features: jax.Array, num_cameras: int) -> jax.Array:
    """(B*C, Gh, Gw, F) patch features -> (B, C*F): each camera's mean over its patches, cameras
    concatenated in rig order (the features the linear probe and the geometry head read)."""
    pooled = jnp.mean(features, axis=(1, 2))
    return pooled.reshape(-1, num_cameras * pooled.shape[-1])


def _dense(features: int, axes: tuple, name: str) -> nn.Dense:
    return nn.Dense(features, param_dtype=jnp.float32, name=name,
                    kernel_init=nn.with_logical_partitioning(nn.initializers.lecun_normal(), axes),
                    bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), (axes[1],)))


class PerceptionModel(nn.Module):
    """Encoders + heads on (B, C, H, W, 3) uint8 camera frames (see the module docstring)."""

    vision: VisionConfig
    num_cameras: int
    num_classes: int
    num_geometry: int

    @nn.compact
    def __call__(self, images: jax.Array) -> dict[str, jax.Array]:
        """Returns semantic_logits (B, C, Gh, Gw, K), log_depth (B, C, Gh, Gw), geometry (B, G)."""
        if images.ndim != 5 or images.shape[1] != self.num_cameras:
            raise ValueError(f"images: expected (B, {self.num_cameras}, H, W, 3) uint8, got {tuple(images.shape)}")
        b, c = images.shape[:2]
        features = DualVisionEncoder(self.vision, name="encoder")(images.reshape(b * c, *images.shape[2:]))
        gh, gw = features.shape[1:3]
        semantic = _dense(self.num_classes, ("channels", None), "semantic_head")(features)
        log_depth = _dense(1, ("channels", None), "depth_head")(features)[..., 0]
        geometry = _dense(self.num_geometry, ("channels", None), "geometry_head")(pooled_features(features, c))
        return {"semantic_logits": semantic.reshape(b, c, gh, gw, self.num_classes),
                "log_depth": log_depth.reshape(b, c, gh, gw), "geometry": geometry}


def init_params(model: PerceptionModel, rng: jax.Array, image_size: tuple[int, int]) -> dict:
    """Boxed params from a dummy batch of one frame."""
    images = jnp.zeros((1, model.num_cameras, *image_size, 3), jnp.uint8)
    return model.init(rng, images)["params"]
