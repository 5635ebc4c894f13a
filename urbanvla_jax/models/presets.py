"""Named model sizes as ``UrbanVLAConfig`` data: ``tiny``, ``small``, ``navfom7b``.

* ``tiny``: < 1 M parameters, for tests and CI.
* ``small``: trains on 2 CPU cores in minutes and can learn the embedded simulator
  (64x64 cameras, 8x8 patch grids). Widths are even for ``tensor=2`` and multiples
  of 4 where ``fsdp`` shards.
* ``navfom7b``: the paper's scale, NavFoM's base: Qwen2-7B, DINOv2-L/14 and
  SigLIP-so400m/14-384, both run at 336x336 so their patch grids are 24x24.

The trajectory scales (x m, y m, yaw rad) are the simulator's defaults: 8 m covers
the N = 8 waypoints ahead at walking pace, pi the widest heading change. They
live in the config (hence in every checkpoint); a dataset with other statistics
sets its own with ``dataclasses.replace``.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

from urbanvla_jax.models.qwen2 import Qwen2Config
from urbanvla_jax.models.urbanvla import UrbanVLAConfig
from urbanvla_jax.models.vision import VisionConfig
from urbanvla_jax.models.vit import ViTConfig

SIM_TRAJECTORY_SCALE = (8.0, 8.0, math.pi)
# The roadbook's R = 40 m / 2 m waypoints, also as a numeric token for the decoders trained
# from scratch (models.roadbook_token); navfom7b reads the roadbook as text only, as in the paper.
ROADBOOK_WAYPOINTS = 20


def _toy_vision(width: int, layers: int, heads: int, mlp: int, image: int, patch: int,
                fine: int, coarse: int, llm_width: int) -> VisionConfig:
    """Small DINOv2-style + SigLIP-style pair of the same shape on ``image``-sized inputs."""
    vit = dict(hidden_size=width, num_layers=layers, num_heads=heads, mlp_dim=mlp,
               patch_size=patch, image_size=image, unroll_layers=True)
    return VisionConfig(
        dinov2=ViTConfig(variant="dinov2", **vit),
        siglip=ViTConfig(variant="siglip", **vit),
        dinov2_image_size=(image, image),
        siglip_image_size=(image, image),
        fine_grid=fine,
        coarse_grid=coarse,
        llm_width=llm_width,
        projector_hidden=llm_width,
        time_frequencies=8,
    )


def tiny() -> UrbanVLAConfig:
    """< 1 M parameters: 64x64 cameras resized to 32x32, 4x4 patch grids, 2-layer LLM of width 64."""
    return UrbanVLAConfig(
        vision=_toy_vision(width=32, layers=1, heads=2, mlp=64, image=32, patch=8,
                           fine=2, coarse=1, llm_width=64),
        llm=Qwen2Config(vocab_size=2048, hidden_size=64, intermediate_size=128, num_layers=2,
                        num_heads=4, num_kv_heads=2, tie_word_embeddings=True,
                        max_position_embeddings=4096, unroll_layers=True),
        image_size=(64, 64),
        num_waypoints=8,
        max_frames=2,
        num_cameras=4,
        value_layer=1,
        trajectory_scale=SIM_TRAJECTORY_SCALE,
        action_head_hidden=64,
        value_head_hidden=64,
        roadbook_waypoints=ROADBOOK_WAYPOINTS,
    )


def small() -> UrbanVLAConfig:
    """CPU-trainable: ViTs of width 64 on 64x64 (8x8 patch grid), fine 4x4 / coarse 2x2, Qwen2 of width 256."""
    return UrbanVLAConfig(
        vision=_toy_vision(width=64, layers=2, heads=2, mlp=256, image=64, patch=8,
                           fine=4, coarse=2, llm_width=256),
        llm=Qwen2Config(vocab_size=2048, hidden_size=256, intermediate_size=768, num_layers=4,
                        num_heads=4, num_kv_heads=2, tie_word_embeddings=True,
                        max_position_embeddings=4096, unroll_layers=True),
        image_size=(64, 64),
        num_waypoints=8,
        max_frames=4,
        num_cameras=4,
        value_layer=3,
        trajectory_scale=SIM_TRAJECTORY_SCALE,
        action_head_hidden=256,
        value_head_hidden=256,
        roadbook_waypoints=ROADBOOK_WAYPOINTS,
    )


def navfom7b() -> UrbanVLAConfig:
    """Qwen2-7B + DINOv2-L/14 + SigLIP-so400m/14-384 at 336x336 (24x24 grids), bfloat16 compute.

    SigLIP's MAP pooling head is left out: UrbanVLA reads patch features, and the
    published 413 M of the so400m vision tower is without it.
    """
    dinov2 = ViTConfig(variant="dinov2", hidden_size=1024, num_layers=24, num_heads=16,
                       mlp_dim=4096, patch_size=14, image_size=518, layer_norm_eps=1e-6,
                       layerscale_init=1.0, dtype="bfloat16")
    siglip = ViTConfig(variant="siglip", hidden_size=1152, num_layers=27, num_heads=16,
                       mlp_dim=4304, patch_size=14, image_size=384, layer_norm_eps=1e-6,
                       use_head=False, dtype="bfloat16")
    llm = Qwen2Config(vocab_size=152064, hidden_size=3584, intermediate_size=18944,
                      num_layers=28, num_heads=28, num_kv_heads=4, rope_theta=1_000_000.0,
                      rms_norm_eps=1e-6, tie_word_embeddings=False,
                      max_position_embeddings=131072, dtype="bfloat16", remat="full")
    return UrbanVLAConfig(
        vision=VisionConfig(dinov2=dinov2, siglip=siglip, dinov2_image_size=(336, 336),
                            siglip_image_size=(336, 336), fine_grid=8, coarse_grid=2,
                            llm_width=3584, projector_hidden=3584, dtype="bfloat16"),
        llm=llm,
        image_size=(336, 336),
        num_waypoints=8,
        max_frames=8,
        num_cameras=4,
        value_layer=17,
        trajectory_scale=SIM_TRAJECTORY_SCALE,
        action_head_hidden=1024,
        value_head_hidden=1024,
    )


PRESETS: dict[str, Callable[[], UrbanVLAConfig]] = {
    "tiny": tiny, "small": small, "navfom7b": navfom7b,
}


def get(name: str) -> UrbanVLAConfig:
    """The preset called ``name``; ``ValueError`` listing the valid names otherwise."""
    if name not in PRESETS:
        raise ValueError(f"preset: unknown name {name!r}; valid names are {sorted(PRESETS)}")
    return PRESETS[name]()


def with_dtype(model: UrbanVLAConfig, dtype: str) -> UrbanVLAConfig:
    """``model`` with every compute dtype (vision encoders, decoder) set to ``dtype``."""
    vision = dataclasses.replace(
        model.vision,
        dinov2=dataclasses.replace(model.vision.dinov2, dtype=dtype),
        siglip=dataclasses.replace(model.vision.siglip, dtype=dtype),
    )
    return dataclasses.replace(model, vision=vision, llm=dataclasses.replace(model.llm, dtype=dtype))


def with_depth(model: UrbanVLAConfig, llm_layers: int, vision_layers: int) -> UrbanVLAConfig:
    """``model`` with ``llm_layers`` decoder layers and ``vision_layers`` layers in each ViT
    (0 keeps a part's own), widths unchanged; the value layer is kept inside the decoder."""
    for name, value in (("llm_layers", llm_layers), ("vision_layers", vision_layers)):
        if not isinstance(value, int) or value < 0:
            raise ValueError(f"model.{name}: expected an int >= 0 (0 = the preset's), got {value!r}")
    if llm_layers:
        model = dataclasses.replace(model, llm=dataclasses.replace(model.llm, num_layers=llm_layers),
                                    value_layer=min(model.value_layer, llm_layers))
    if vision_layers:
        vision = dataclasses.replace(
            model.vision,
            dinov2=dataclasses.replace(model.vision.dinov2, num_layers=vision_layers),
            siglip=dataclasses.replace(model.vision.siglip, num_layers=vision_layers),
        )
        model = dataclasses.replace(model, vision=vision)
    return model


def from_config(model: Mapping[str, Any]) -> UrbanVLAConfig:
    """The model of a run config's ``model`` section: the named ``preset``, with ``dtype`` (when
    not empty) overriding compute dtypes, ``trajectory_scale`` (when not empty) the target scales,
    ``roadbook_waypoints`` (when >= 0) the roadbook token's size and ``llm_layers`` /
    ``vision_layers`` (when > 0) the depths (``with_depth``: e.g. a reduced-depth 7B to time)."""
    config = with_depth(get(model["preset"]), model.get("llm_layers", 0), model.get("vision_layers", 0))
    roadbook_waypoints = model.get("roadbook_waypoints", -1)   # absent in older runs' configs
    if roadbook_waypoints >= 0:
        config = dataclasses.replace(config, roadbook_waypoints=int(roadbook_waypoints))
    if model.get("trajectory_scale"):
        config = dataclasses.replace(config, trajectory_scale=tuple(float(s) for s in model["trajectory_scale"]))
    if model.get("dtype"):
        config = with_dtype(config, model["dtype"])
    return config
