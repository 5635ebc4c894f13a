"""Visual tokens of UrbanVLA: DINOv2 ⊕ SigLIP features, grid pooling, projector, indicators.

Per (frame, camera) image the two encoders run on the same pixels (each resized to its
own input size so that their patch grids align) and their patch features are concatenated
along channels. The patch grid is average-pooled to ``fine_grid``² tokens for the newest
frame and ``coarse_grid``² tokens for history frames, projected into the LLM width, and
each block is preceded by an indicator token that encodes the frame's time and the
camera's azimuth.

Token layout (``VisualTokenizer``): blocks ordered frames oldest -> newest, cameras in
order within a frame; each block is ``[indicator][pooled tokens]``.
"""
from __future__ import annotations

import dataclasses
import math

import einops
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.models import ops
from urbanvla_jax.models.vit import ViT, ViTConfig

# Normalisation of each encoder's HF image processor, per RGB channel, on [0, 1] pixels.
DINOV2_MEAN = (0.485, 0.456, 0.406)
DINOV2_STD = (0.229, 0.224, 0.225)
SIGLIP_MEAN = (0.5, 0.5, 0.5)
SIGLIP_STD = (0.5, 0.5, 0.5)
# Longest period (in input units: seconds for time, unitless for cos/sin) of the
# sinusoidal features of the indicator token.
SINUSOID_MAX_PERIOD = 100.0


@dataclasses.dataclass(frozen=True, kw_only=True)
class VisionConfig:
    """The dual encoder and the visual-token layout."""

    dinov2: ViTConfig
    siglip: ViTConfig
    dinov2_image_size: tuple[int, int]  # (H, W) resize target of the DINOv2 input
    siglip_image_size: tuple[int, int]  # (H, W) of SigLIP; same patch grid as DINOv2
    feature_layer: int = -1  # HF hidden_states index fed to the projector (-2 = penultimate)
    fine_grid: int = 8  # newest frame: fine_grid x fine_grid tokens per camera
    coarse_grid: int = 2  # history frames
    llm_width: int
    projector_hidden: int
    time_frequencies: int = 16  # sinusoidal frequencies of the indicator token
    dtype: str = "float32"  # compute dtype of projector and indicator MLPs

    def __post_init__(self):
        if self.dinov2.variant != "dinov2" or self.siglip.variant != "siglip":
            raise ValueError(
                "VisionConfig: expected dinov2.variant='dinov2' and siglip.variant='siglip', "
                f"got {self.dinov2.variant!r} and {self.siglip.variant!r}"
            )
        grids = {}
        for name, vit, size in (
            ("dinov2_image_size", self.dinov2, self.dinov2_image_size),
            ("siglip_image_size", self.siglip, self.siglip_image_size),
        ):
            if len(size) != 2 or any(s <= 0 or s % vit.patch_size for s in size):
                raise ValueError(
                    f"VisionConfig.{name}: expected (H, W) positive multiples of the patch "
                    f"size {vit.patch_size}, got {size}"
                )
            grids[name] = (size[0] // vit.patch_size, size[1] // vit.patch_size)
        if grids["dinov2_image_size"] != grids["siglip_image_size"]:
            raise ValueError(
                "VisionConfig: the two encoders' patch grids must align to concatenate features; "
                f"dinov2_image_size {self.dinov2_image_size} gives {grids['dinov2_image_size']}, "
                f"siglip_image_size {self.siglip_image_size} gives {grids['siglip_image_size']}"
            )
        gh, gw = grids["dinov2_image_size"]
        for name in ("fine_grid", "coarse_grid"):
            g = getattr(self, name)
            if g <= 0 or gh % g or gw % g:
                raise ValueError(f"VisionConfig.{name}: {g} does not divide the patch grid {gh}x{gw}")
        for vit in (self.dinov2, self.siglip):
            n = vit.num_layers
            if not -(n + 1) <= self.feature_layer <= n:
                raise ValueError(
                    f"VisionConfig.feature_layer: {self.feature_layer} is not an HF hidden-state "
                    f"index of a {n}-layer {vit.variant} (valid: {-(n + 1)}..{n})"
                )

    @property
    def patch_grid(self) -> tuple[int, int]:
        """(Gh, Gw) patch grid shared by both encoders."""
        return (
            self.dinov2_image_size[0] // self.dinov2.patch_size,
            self.dinov2_image_size[1] // self.dinov2.patch_size,
        )

    @property
    def feature_dim(self) -> int:
        """Channels of the concatenated patch features (D_dino + D_siglip)."""
        return self.dinov2.hidden_size + self.siglip.hidden_size


def block_lengths(config: VisionConfig, num_frames: int, num_cameras: int) -> np.ndarray:
    """Tokens per (frame, camera) block, ``(T*C,)`` int32 in token order: 1 + g²."""
    per_frame = [config.coarse_grid**2] * (num_frames - 1) + [config.fine_grid**2]
    return np.repeat(1 + np.asarray(per_frame, np.int32), num_cameras)


def visual_block_index(config: VisionConfig, num_frames: int, num_cameras: int) -> np.ndarray:
    """``(S_vis,)`` int32: ``t*C + c`` of the block each visual token belongs to."""
    lengths = block_lengths(config, num_frames, num_cameras)
    return np.repeat(np.arange(num_frames * num_cameras, dtype=np.int32), lengths)


def num_visual_tokens(config: VisionConfig, num_frames: int, num_cameras: int) -> int:
    """S_vis = C * ((T-1) * (1 + coarse²) + 1 + fine²)."""
    return int(block_lengths(config, num_frames, num_cameras).sum())


def grid_pool(features: jax.Array, grid: int) -> jax.Array:
    """Average-pools a patch grid to ``grid`` x ``grid`` cells.

    Args:
      features: (N, Gh, Gw, F), Gh and Gw divisible by ``grid``.
    Returns:
      (N, grid*grid, F), cells in row-major order.
    """
    if features.ndim != 4:
        raise ValueError(f"features: expected shape (N, Gh, Gw, F), got {tuple(features.shape)}")
    gh, gw = features.shape[1:3]
    if grid <= 0 or gh % grid or gw % grid:
        raise ValueError(f"grid: {grid} does not divide the patch grid {gh}x{gw}")
    return einops.reduce(features, "n (g1 h) (g2 w) f -> n (g1 g2) f", "mean", g1=grid, g2=grid)


def sinusoidal_features(x: jax.Array, num_frequencies: int) -> jax.Array:
    """``[sin(x w_k), cos(x w_k)]`` with periods geometric from 2π to ``SINUSOID_MAX_PERIOD``.

    (...,) -> (..., 2 * num_frequencies) float32.
    """
    exponents = np.arange(num_frequencies) / max(num_frequencies - 1, 1)
    frequencies = jnp.asarray(np.exp(-math.log(SINUSOID_MAX_PERIOD / (2 * np.pi)) * exponents), jnp.float32)
    angles = x.astype(jnp.float32)[..., None] * frequencies
    return jnp.concatenate([jnp.sin(angles), jnp.cos(angles)], axis=-1)


def _check_images(images, rank: int, layout: str) -> None:
    shape = tuple(images.shape)
    if len(shape) != rank or shape[-1] != 3:
        hint = " (channels-first given; expected channels-last)" if len(shape) == rank and shape[-3] == 3 else ""
        raise ValueError(f"images: expected shape {layout} with 3 channels last, got {shape}{hint}")
    if images.dtype != jnp.uint8:
        raise ValueError(f"images: expected dtype uint8 (0..255 RGB), got {images.dtype}")


def _normalise(images01: jax.Array, size: tuple[int, int], mean, std) -> jax.Array:
    """(N, H, W, 3) in [0, 1] -> (N, 3, h, w) HF pixel_values of one encoder."""
    n = images01.shape[0]
    if images01.shape[1:3] != tuple(size):
        images01 = jax.image.resize(images01, (n, *size, 3), method="bicubic", antialias=True)
    pixels = (images01 - jnp.asarray(mean, jnp.float32)) / jnp.asarray(std, jnp.float32)
    return pixels.transpose(0, 3, 1, 2)


class DualVisionEncoder(nn.Module):
    """DINOv2 and SigLIP on the same images, patch features concatenated on channels."""

    config: VisionConfig

    @nn.compact
    def __call__(self, images: jax.Array) -> jax.Array:
        """(N, H, W, 3) uint8 at any size -> (N, Gh, Gw, D_dino + D_siglip).

        Features are ``hidden_states[feature_layer]`` of each encoder with the DINOv2
        cls token dropped.
        """
        _check_images(images, 4, "(N, H, W, 3)")
        cfg = self.config
        images01 = images.astype(jnp.float32) / 255.0
        gh, gw = cfg.patch_grid
        features = []
        for vit, size, mean, std in (
            (cfg.dinov2, cfg.dinov2_image_size, DINOV2_MEAN, DINOV2_STD),
            (cfg.siglip, cfg.siglip_image_size, SIGLIP_MEAN, SIGLIP_STD),
        ):
            pixels = _normalise(images01, size, mean, std).astype(vit.dtype)
            hidden = ViT(vit, name=vit.variant).hidden_state(pixels, cfg.feature_layer)
            patches = hidden[:, vit.num_prefix_tokens :]
            features.append(patches.reshape(patches.shape[0], gh, gw, vit.hidden_size).astype(jnp.float32))
        return nn.with_logical_constraint(jnp.concatenate(features, axis=-1), ("batch", None, None, "channels"))


class Projector(nn.Module):
    """Linear -> GELU -> Linear from vision features into the LLM width."""

    config: VisionConfig

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        """(..., F) -> (..., llm_width)."""
        cfg = self.config
        h = nn.Dense(
            cfg.projector_hidden,
            dtype=cfg.dtype,
            param_dtype=jnp.float32,
            kernel_init=nn.with_logical_partitioning(nn.initializers.lecun_normal(), ("channels", "mlp")),
            bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), ("mlp",)),
            name="fc1",
        )(features)
        h = ops.gelu(h)
        return nn.Dense(
            cfg.llm_width,
            dtype=cfg.dtype,
            param_dtype=jnp.float32,
            kernel_init=nn.with_logical_partitioning(nn.initializers.lecun_normal(), ("mlp", "embed")),
            bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), ("embed",)),
            name="fc2",
        )(h)


class _MLP(nn.Module):
    """Two-layer GELU MLP to ``width`` (the indicator's time and view encoders)."""

    width: int
    dtype: str

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        dense = lambda name, axes: nn.Dense(  # noqa: E731
            self.width,
            dtype=self.dtype,
            param_dtype=jnp.float32,
            kernel_init=nn.with_logical_partitioning(nn.initializers.lecun_normal(), axes),
            bias_init=nn.with_logical_partitioning(nn.initializers.zeros_init(), (axes[1],)),
            name=name,
        )
        return dense("fc2", ("mlp", "embed"))(ops.gelu(dense("fc1", ("channels", "mlp"))(x)))


class IndicatorTokens(nn.Module):
    """One token per (frame, camera): learned base + MLP(sin(time)) + MLP(sin(cos/sin azimuth))."""

    config: VisionConfig

    @nn.compact
    def __call__(self, time: jax.Array, azimuth: jax.Array) -> jax.Array:
        """Indicator tokens.

        Args:
          time: (B, T) float32 frame times relative to the newest frame (seconds, <= 0).
          azimuth: (B, C) float32 camera azimuths (radians, CCW from forward).
        Returns:
          (B, T, C, llm_width).
        """
        if time.ndim != 2 or azimuth.ndim != 2 or time.shape[0] != azimuth.shape[0]:
            raise ValueError(
                f"time, azimuth: expected shapes (B, T) and (B, C), got {tuple(time.shape)} "
                f"and {tuple(azimuth.shape)}"
            )
        cfg = self.config
        base = self.param(
            "base",
            nn.with_logical_partitioning(nn.initializers.normal(0.02), ("embed",)),
            (cfg.llm_width,),
            jnp.float32,
        )
        k = cfg.time_frequencies
        time_token = _MLP(cfg.llm_width, cfg.dtype, name="time_mlp")(sinusoidal_features(time, k))
        # cos/sin make the view code continuous across the ±π wrap of the azimuth.
        direction = jnp.stack([jnp.cos(azimuth), jnp.sin(azimuth)], axis=-1)
        view_features = sinusoidal_features(direction, k).reshape(*azimuth.shape, 4 * k)
        view_token = _MLP(cfg.llm_width, cfg.dtype, name="view_mlp")(view_features)
        return base.astype(cfg.dtype) + time_token[:, :, None, :] + view_token[:, None, :, :]


class VisualTokenizer(nn.Module):
    """Frames x cameras -> the visual token sequence of the LLM (layout in the module docstring)."""

    config: VisionConfig

    @nn.compact
    def __call__(self, images: jax.Array, time: jax.Array, azimuth: jax.Array):
        """Visual tokens and the block of each.

        Args:
          images: (B, T, C, H, W, 3) uint8, frames oldest -> newest.
          time: (B, T) float32 seconds relative to the newest frame.
          azimuth: (B, C) float32 radians.
        Returns:
          ``(tokens (B, S_vis, llm_width), block_index (S_vis,) int32 numpy)`` with
          ``S_vis = num_visual_tokens(config, T, C)`` and ``block_index = t*C + c``.
        """
        _check_images(images, 6, "(B, T, C, H, W, 3)")
        b, t, c, h, w = images.shape[:5]
        if tuple(time.shape) != (b, t):
            raise ValueError(f"time: expected shape (B, T) = {(b, t)}, got {tuple(time.shape)}")
        if tuple(azimuth.shape) != (b, c):
            raise ValueError(f"azimuth: expected shape (B, C) = {(b, c)}, got {tuple(azimuth.shape)}")
        cfg = self.config
        gh, gw = cfg.patch_grid
        features = DualVisionEncoder(cfg, name="encoder")(images.reshape(b * t * c, h, w, 3))
        features = features.reshape(b, t, c, gh, gw, cfg.feature_dim)
        projector = Projector(cfg, name="projector")
        indicators = IndicatorTokens(cfg, name="indicator")(time, azimuth)

        def blocks(frames: jax.Array, grid: int, frame_indicators: jax.Array) -> jax.Array:
            n_frames = frames.shape[1]
            pooled = grid_pool(frames.reshape(b * n_frames * c, gh, gw, cfg.feature_dim), grid)
            tokens = projector(pooled).reshape(b, n_frames, c, grid * grid, cfg.llm_width)
            tokens = jnp.concatenate([frame_indicators[:, :, :, None], tokens.astype(frame_indicators.dtype)], axis=3)
            return tokens.reshape(b, -1, cfg.llm_width)

        parts = []
        if t > 1:
            parts.append(blocks(features[:, :-1], cfg.coarse_grid, indicators[:, :-1]))
        parts.append(blocks(features[:, -1:], cfg.fine_grid, indicators[:, -1:]))
        tokens = nn.with_logical_constraint(jnp.concatenate(parts, axis=1), ("batch", "length", "embed"))
        return tokens, visual_block_index(cfg, t, c)
