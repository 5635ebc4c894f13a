"""Vision Transformer encoders: DINOv2 and SigLIP as two configurations of one ViT.

* ``dinov2``: a cls token, LayerScale after attention and MLP, exact GELU, and
  position embeddings bicubically interpolated to any input grid (as HF ``Dinov2Model``).
* ``siglip``: no cls token, tanh-approximated GELU, learned positions (interpolated the
  same way when the grid differs from pretraining, as HF ``interpolate_pos_encoding=True``),
  a final ``post_layernorm`` and, optionally, the multihead-attention-pooling (MAP) head.

Inputs follow the HF layout ``pixel_values (B, 3, H, W)`` float32, already normalised;
``H`` and ``W`` must be multiples of the patch size. Hidden states use HF indexing:
``hidden_states[0]`` is the embedding output, ``hidden_states[i]`` the output of layer
``i`` (before the final norm); ``last_hidden_state`` is after the final norm.

The HF builders for ``Dinov2Model``, ``SiglipVisionModel`` and (vision tower of)
``SiglipModel`` are registered here with ``hf.register_architecture``.
"""
from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Sequence

import einops
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.models import hf, ops

VARIANTS = ("dinov2", "siglip")
NUM_CHANNELS = 3
# HF ``hidden_act`` each variant implements.
_HIDDEN_ACT = {"dinov2": "gelu", "siglip": "gelu_pytorch_tanh"}
# torch's bicubic convolution coefficient (``upsample_bicubic2d``); PIL uses -0.5.
_TORCH_CUBIC_A = -0.75


@dataclasses.dataclass(frozen=True)
class ViTConfig:
    """Shape and flavour of one ViT encoder."""

    variant: str
    hidden_size: int
    num_layers: int
    num_heads: int
    mlp_dim: int
    patch_size: int
    image_size: int  # pretraining resolution: sets the (image_size // patch)^2 position grid
    layer_norm_eps: float = 1e-6
    layerscale_init: float = 1.0  # dinov2 only
    use_head: bool = False  # siglip MAP pooling head (HF vision_use_head)
    dtype: str = "float32"
    unroll_layers: bool = False  # the layer scan as straight-line code (as Qwen2Config's)

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"ViTConfig.variant: expected one of {VARIANTS}, got {self.variant!r}")
        if self.hidden_size % self.num_heads:
            raise ValueError(
                f"ViTConfig.hidden_size: {self.hidden_size} is not divisible by num_heads {self.num_heads}"
            )
        # image_size need not be a multiple (SigLIP so400m: 384 px, patch 14 -> 27x27 grid).
        if self.image_size < self.patch_size:
            raise ValueError(
                f"ViTConfig.image_size: {self.image_size} is smaller than patch_size {self.patch_size}"
            )
        if self.use_head and self.variant != "siglip":
            raise ValueError("ViTConfig.use_head: the MAP pooling head exists only for variant 'siglip'")
        jnp.dtype(self.dtype)

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @property
    def has_cls(self) -> bool:
        return self.variant == "dinov2"

    @property
    def num_prefix_tokens(self) -> int:
        """Tokens before the patch tokens (the cls token of DINOv2)."""
        return 1 if self.has_cls else 0

    @property
    def position_grid(self) -> int:
        """Side of the square grid of pretrained position embeddings."""
        return self.image_size // self.patch_size

    @classmethod
    def from_hf(cls, config_json: dict) -> ViTConfig:
        """Our config from an HF ``config.json`` (dinov2, siglip_vision_model or siglip).

        Missing keys take the HF defaults of transformers 5.x; options this module does
        not implement (SwiGLU FFN, no qkv bias, other activations) raise ``ValueError``.
        """
        model_type = config_json.get("model_type")
        if model_type == "siglip":
            config_json = config_json.get("vision_config") or {}
            model_type = "siglip_vision_model"
        if model_type == "dinov2":
            return cls._from_hf_dinov2(config_json)
        if model_type == "siglip_vision_model":
            return cls._from_hf_siglip(config_json)
        raise ValueError(
            f"config_json: model_type {model_type!r} is not a ViT we implement "
            "(expected 'dinov2', 'siglip_vision_model' or 'siglip')"
        )

    @classmethod
    def _from_hf_dinov2(cls, c: dict) -> ViTConfig:
        _require(c, "hidden_act", "gelu", _HIDDEN_ACT["dinov2"])
        _require(c, "use_swiglu_ffn", False, False)
        _require(c, "qkv_bias", True, True)
        _require(c, "num_channels", NUM_CHANNELS, NUM_CHANNELS)
        hidden = int(c.get("hidden_size", 768))
        return cls(
            variant="dinov2",
            hidden_size=hidden,
            num_layers=int(c.get("num_hidden_layers", 12)),
            num_heads=int(c.get("num_attention_heads", 12)),
            mlp_dim=int(hidden * c.get("mlp_ratio", 4)),
            patch_size=_square(c, "patch_size", 14),
            image_size=_square(c, "image_size", 224),
            layer_norm_eps=float(c.get("layer_norm_eps", 1e-6)),
            layerscale_init=float(c.get("layerscale_value", 1.0)),
        )

    @classmethod
    def _from_hf_siglip(cls, c: dict) -> ViTConfig:
        _require(c, "hidden_act", "gelu_pytorch_tanh", _HIDDEN_ACT["siglip"])
        _require(c, "num_channels", NUM_CHANNELS, NUM_CHANNELS)
        return cls(
            variant="siglip",
            hidden_size=int(c.get("hidden_size", 768)),
            num_layers=int(c.get("num_hidden_layers", 12)),
            num_heads=int(c.get("num_attention_heads", 12)),
            mlp_dim=int(c.get("intermediate_size", 3072)),
            patch_size=_square(c, "patch_size", 16),
            image_size=_square(c, "image_size", 224),
            layer_norm_eps=float(c.get("layer_norm_eps", 1e-6)),
            use_head=bool(c.get("vision_use_head", True)),
        )


def _require(c: dict, key: str, default, expected) -> None:
    value = c.get(key, default)
    if value != expected:
        raise ValueError(f"config_json[{key!r}]: only {expected!r} is supported, got {value!r}")


def _square(c: dict, key: str, default: int) -> int:
    value = c.get(key, default)
    if isinstance(value, Sequence):
        if len(value) != 2 or value[0] != value[1]:
            raise ValueError(f"config_json[{key!r}]: only square sizes are supported, got {value!r}")
        value = value[0]
    return int(value)


def bicubic_resize_matrix(in_size: int, out_size: int) -> np.ndarray:
    """Linear map of torch's 1-D bicubic resampling, ``(out_size, in_size)`` float64.

    Mirrors ``F.interpolate(mode="bicubic", align_corners=False, antialias=False)`` with
    an explicit ``size`` (the call HF DINOv2 / SigLIP make in transformers 5.x): source
    coordinate ``(dst + 0.5) * in/out - 0.5`` (not clamped), Keys kernel with
    ``A = -0.75``, out-of-range taps clamped to the border sample.
    """
    a = _TORCH_CUBIC_A

    def near(x):  # |x| <= 1
        return ((a + 2) * x - (a + 3)) * x * x + 1

    def far(x):  # 1 < |x| < 2
        return ((a * x - 5 * a) * x + 8 * a) * x - 4 * a

    matrix = np.zeros((out_size, in_size))
    scale = in_size / out_size
    for dst in range(out_size):
        source = scale * (dst + 0.5) - 0.5
        base = math.floor(source)
        t = source - base
        weights = (far(t + 1), near(t), near(1 - t), far(2 - t))
        for offset, weight in zip((-1, 0, 1, 2), weights):
            matrix[dst, min(max(base + offset, 0), in_size - 1)] += weight
    return matrix


def interpolate_positions(positions: jax.Array, grid: int, out_h: int, out_w: int) -> jax.Array:
    """Bicubic resampling of a square position grid, as HF ``interpolate_pos_encoding``.

    Args:
      positions: (grid*grid, D) row-major position embeddings.
      out_h, out_w: target patch grid.
    Returns:
      (out_h*out_w, D), row-major; the input itself when the grid is unchanged.
    """
    if (out_h, out_w) == (grid, grid):
        return positions
    rows = jnp.asarray(bicubic_resize_matrix(grid, out_h), positions.dtype)
    cols = jnp.asarray(bicubic_resize_matrix(grid, out_w), positions.dtype)
    square = positions.reshape(grid, grid, -1)
    # HIGHEST: accelerators would otherwise run this float32 product at bf16 precision.
    out = jnp.einsum("hi,wj,ijd->hwd", rows, cols, square, precision=jax.lax.Precision.HIGHEST)
    return out.reshape(out_h * out_w, -1)


def check_pixel_values(pixel_values, config: ViTConfig) -> tuple[int, int]:
    """Validates HF-layout pixels; returns the patch grid (H/patch, W/patch).

    Raises ``ValueError`` naming ``pixel_values`` for a wrong rank, layout (NHWC given),
    channel count, dtype, or a size that is not a multiple of the patch.
    """
    shape = tuple(pixel_values.shape)
    if len(shape) != 4:
        raise ValueError(f"pixel_values: expected shape (B, 3, H, W), got {shape}")
    if shape[1] != NUM_CHANNELS:
        hint = " (looks like NHWC; transpose to NCHW)" if shape[-1] == NUM_CHANNELS else ""
        raise ValueError(
            f"pixel_values: expected {NUM_CHANNELS} channels on axis 1 (B, 3, H, W), got shape {shape}{hint}"
        )
    if not jnp.issubdtype(pixel_values.dtype, jnp.floating):
        raise ValueError(
            f"pixel_values: expected normalised floating-point values, got dtype {pixel_values.dtype}"
        )
    height, width = shape[2], shape[3]
    p = config.patch_size
    if height % p or width % p or height == 0 or width == 0:
        raise ValueError(
            f"pixel_values: height and width must be positive multiples of the patch size {p}, "
            f"got {height}x{width}"
        )
    return height // p, width // p


def _dense_init(axes: tuple[str, ...]):
    return nn.with_logical_partitioning(nn.initializers.lecun_normal(), axes)


def _zeros(axes: tuple[str, ...]):
    return nn.with_logical_partitioning(nn.initializers.zeros_init(), axes)


def _layer_norm(config: ViTConfig, name: str) -> nn.LayerNorm:
    return nn.LayerNorm(
        epsilon=config.layer_norm_eps,
        dtype=config.dtype,
        param_dtype=jnp.float32,
        use_fast_variance=False,  # E[(x-mean)^2], as torch, for 1e-5 parity
        scale_init=nn.with_logical_partitioning(nn.initializers.ones_init(), ("norm",)),
        bias_init=_zeros(("norm",)),
        name=name,
    )


class PatchEmbedding(nn.Module):
    """Patchify + linear projection, cls token and (interpolated) position embeddings."""

    config: ViTConfig

    @nn.compact
    def __call__(self, pixel_values: jax.Array) -> jax.Array:
        """(B, 3, H, W) -> (B, [1+] (H/p)(W/p), D)."""
        cfg = self.config
        p = cfg.patch_size
        grid_h, grid_w = pixel_values.shape[2] // p, pixel_values.shape[3] // p
        # (c, p, q) order matches a flattened torch Conv2d weight (D, 3, p, p).
        patches = einops.rearrange(pixel_values, "b c (h p) (w q) -> b (h w) (c p q)", p=p, q=p)
        x = nn.Dense(
            cfg.hidden_size,
            dtype=cfg.dtype,
            param_dtype=jnp.float32,
            kernel_init=_dense_init(("channels", "embed")),
            bias_init=_zeros(("embed",)),
            name="projection",
        )(patches.astype(cfg.dtype))
        num_positions = cfg.num_prefix_tokens + cfg.position_grid**2
        positions = self.param(
            "position_embeddings",
            nn.with_logical_partitioning(nn.initializers.normal(0.02), ("patches", "embed")),
            (num_positions, cfg.hidden_size),
            jnp.float32,
        )
        patch_positions = interpolate_positions(
            positions[cfg.num_prefix_tokens :], cfg.position_grid, grid_h, grid_w
        )
        x = x + patch_positions.astype(cfg.dtype)
        if cfg.has_cls:
            cls = self.param(
                "cls_token",
                nn.with_logical_partitioning(nn.initializers.normal(0.02), ("embed",)),
                (cfg.hidden_size,),
                jnp.float32,
            )
            cls = jnp.broadcast_to((cls + positions[0]).astype(cfg.dtype), (x.shape[0], 1, cfg.hidden_size))
            x = jnp.concatenate([cls, x], axis=1)
        return nn.with_logical_constraint(x, ("batch", "patches", "embed"))


class HeadProjection(nn.Module):
    """Linear map between the model width and (heads, head_dim), as one einsum.

    ``nn.DenseGeneral`` initialises multi-axis kernels flat and reshapes them, which
    breaks logical sharding constraints under a mesh; this keeps the kernel's own shape.
    """

    config: ViTConfig
    to_heads: bool  # (.., D) -> (.., H, hd) if True, else (.., H, hd) -> (.., D)

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        d, h, hd = cfg.hidden_size, cfg.num_heads, cfg.head_dim
        if self.to_heads:
            shape, axes, fan = (d, h, hd), ("embed", "heads", "head_dim"), dict(in_axis=0, out_axis=(1, 2))
            bias_shape, bias_axes, equation = (h, hd), ("heads", "head_dim"), "...d,dhk->...hk"
        else:
            shape, axes, fan = (h, hd, d), ("heads", "head_dim", "embed"), dict(in_axis=(0, 1), out_axis=2)
            bias_shape, bias_axes, equation = (d,), ("embed",), "...hk,hkd->...d"
        init = nn.initializers.variance_scaling(1.0, "fan_in", "truncated_normal", **fan)
        kernel = self.param("kernel", nn.with_logical_partitioning(init, axes), shape, jnp.float32)
        bias = self.param("bias", _zeros(bias_axes), bias_shape, jnp.float32)
        return jnp.einsum(equation, x, kernel.astype(cfg.dtype)) + bias.astype(cfg.dtype)


class Attention(nn.Module):
    """Multi-head attention without mask (every token sees every token)."""

    config: ViTConfig

    @nn.compact
    def __call__(self, inputs_q: jax.Array, inputs_kv: jax.Array) -> jax.Array:
        """(B, Q, D), (B, K, D) -> (B, Q, D)."""
        cfg = self.config
        heads = ("batch", "patches", "heads", "head_dim")
        q = nn.with_logical_constraint(HeadProjection(cfg, True, name="query")(inputs_q), heads)
        k = nn.with_logical_constraint(HeadProjection(cfg, True, name="key")(inputs_kv), heads)
        v = nn.with_logical_constraint(HeadProjection(cfg, True, name="value")(inputs_kv), heads)
        out = nn.with_logical_constraint(ops.attention(q, k, v, None), heads)
        return HeadProjection(cfg, False, name="out")(out)


class MLP(nn.Module):
    """fc1 -> GELU (exact for DINOv2, tanh for SigLIP) -> fc2."""

    config: ViTConfig

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        cfg = self.config
        dense = functools.partial(nn.Dense, dtype=cfg.dtype, param_dtype=jnp.float32)
        h = dense(cfg.mlp_dim, kernel_init=_dense_init(("embed", "mlp")), bias_init=_zeros(("mlp",)), name="fc1")(x)
        h = nn.with_logical_constraint(h, ("batch", "patches", "mlp"))
        h = ops.gelu(h, approximate=cfg.variant == "siglip")
        return dense(
            cfg.hidden_size, kernel_init=_dense_init(("mlp", "embed")), bias_init=_zeros(("embed",)), name="fc2"
        )(h)


class EncoderLayer(nn.Module):
    """Pre-norm transformer block, the body of the layer scan.

    The scan carry is ``(hidden, selected)``: ``selected`` keeps the output of layer
    ``select_layer`` (HF index) so one chosen hidden state is available without
    stacking all of them; with ``collect`` every layer's output is also emitted.
    """

    config: ViTConfig
    collect: bool = False
    select_layer: int = 0

    @nn.compact
    def __call__(self, carry, layer_index):
        x, selected = carry
        cfg = self.config
        h = _layer_norm(cfg, "norm1")(x)
        h = Attention(cfg, name="attention")(h, h)
        if cfg.has_cls:
            h = h * self._layerscale("layerscale1").astype(h.dtype)
        x = x + h
        h = MLP(cfg, name="mlp")(_layer_norm(cfg, "norm2")(x))
        if cfg.has_cls:
            h = h * self._layerscale("layerscale2").astype(h.dtype)
        x = nn.with_logical_constraint(x + h, ("batch", "patches", "embed"))
        selected = jnp.where(layer_index + 1 == self.select_layer, x, selected)
        return (x, selected), (x if self.collect else None)

    def _layerscale(self, name: str) -> jax.Array:
        init = nn.initializers.constant(self.config.layerscale_init)
        return self.param(name, nn.with_logical_partitioning(init, ("norm",)), (self.config.hidden_size,), jnp.float32)


class Encoder(nn.Module):
    """``num_layers`` EncoderLayers as one ``nn.scan`` (params stacked on ``layers``)."""

    config: ViTConfig

    @nn.compact
    def __call__(self, x: jax.Array, *, collect: bool, select_layer: int):
        """Returns (final hidden, hidden of layer ``select_layer``, stacked outputs or None)."""
        cfg = self.config
        layers = nn.scan(
            EncoderLayer,
            variable_axes={"params": 0},
            split_rngs={"params": True},
            in_axes=0,
            length=cfg.num_layers,
            unroll=cfg.num_layers if cfg.unroll_layers else 1,
            metadata_params={nn.PARTITION_NAME: "layers"},
        )(cfg, collect=collect, select_layer=select_layer, name="layers")
        (x, selected), stacked = layers((x, x), jnp.arange(cfg.num_layers))
        return x, selected, stacked


class MAPHead(nn.Module):
    """SigLIP multihead attention pooling: a learned probe attends over all tokens."""

    config: ViTConfig

    @nn.compact
    def __call__(self, hidden: jax.Array) -> jax.Array:
        """(B, P, D) -> (B, D)."""
        cfg = self.config
        probe = self.param(
            "probe",
            nn.with_logical_partitioning(nn.initializers.normal(1.0), ("embed",)),
            (cfg.hidden_size,),
            jnp.float32,
        )
        probe = jnp.broadcast_to(probe.astype(cfg.dtype), (hidden.shape[0], 1, cfg.hidden_size))
        x = Attention(cfg, name="attention")(probe, hidden)
        x = x + MLP(cfg, name="mlp")(_layer_norm(cfg, "norm")(x))
        return x[:, 0]


class ViT(nn.Module):
    """DINOv2- or SigLIP-style vision transformer (see module docstring)."""

    config: ViTConfig

    def setup(self):
        self.embeddings = PatchEmbedding(self.config)
        self.encoder = Encoder(self.config)
        self.post_norm = _layer_norm(self.config, "post_norm")
        if self.config.use_head:
            self.head = MAPHead(self.config)

    def __call__(self, pixel_values: jax.Array, *, return_hidden_states: bool = False):
        """Encodes images.

        Args:
          pixel_values: (B, 3, H, W) float, normalised; H, W multiples of the patch.
          return_hidden_states: also return all hidden states (HF indexing).
        Returns:
          last_hidden_state (B, [1+] (H/p)(W/p), D) after the final norm, or
          ``(last_hidden_state, hidden_states)`` with ``num_layers + 1`` entries.
        """
        last, _, hidden_states = self._forward(pixel_values, collect=return_hidden_states, select_layer=0)
        if return_hidden_states:
            return last, hidden_states
        return last

    def hidden_state(self, pixel_values: jax.Array, layer: int) -> jax.Array:
        """``hidden_states[layer]`` (HF indexing, negative counts from the end) alone.

        Cheaper than ``return_hidden_states``: only the chosen layer is kept.
        Returns (B, [1+] (H/p)(W/p), D).
        """
        n = self.config.num_layers
        if not -(n + 1) <= layer <= n:
            raise ValueError(f"layer: expected an HF hidden-state index in [{-(n + 1)}, {n}], got {layer}")
        _, selected, _ = self._forward(pixel_values, collect=False, select_layer=layer % (n + 1))
        return selected

    def pool(self, last_hidden_state: jax.Array) -> jax.Array:
        """SigLIP MAP head (HF ``pooler_output``): (B, P, D) -> (B, D)."""
        if not self.config.use_head:
            raise ValueError("pool: this ViTConfig has use_head=False (no MAP pooling head)")
        return self.head(last_hidden_state)

    def _forward(self, pixel_values, *, collect: bool, select_layer: int):
        check_pixel_values(pixel_values, self.config)
        embedded = self.embeddings(pixel_values)
        x, selected, stacked = self.encoder(embedded, collect=collect, select_layer=select_layer)
        last = nn.with_logical_constraint(self.post_norm(x), ("batch", "patches", "embed"))
        if self.config.use_head and self.is_initializing():
            # The head is only run by `pool`; create its params so that init and
            # HF checkpoints give the same tree.
            self.head(last)
        hidden_states = None
        if collect:
            hidden_states = (embedded,) + tuple(stacked[i] for i in range(self.config.num_layers))
        return last, selected, hidden_states


# --------------------------------------------------------------------------------------
# Hugging Face checkpoints
# --------------------------------------------------------------------------------------


def _first_present(reader: hf.TensorReader, candidates: Sequence[str]) -> str:
    """The first module name of ``candidates`` whose ``.weight`` is in the checkpoint.

    Falls back to the first candidate, so that the missing-tensor error names it.
    """
    return next((name for name in candidates if f"{name}.weight" in reader), candidates[0])


def _linear(reader, name: str, d_in: int, d_out: int) -> dict:
    return {
        "kernel": reader.take(f"{name}.weight", (d_in, d_out), transpose=True),
        "bias": reader.take(f"{name}.bias", (d_out,)),
    }


def _norm(reader, name: str, dim: int) -> dict:
    return {"scale": reader.take(f"{name}.weight", (dim,)), "bias": reader.take(f"{name}.bias", (dim,))}


def _heads_in(reader, name: str, cfg: ViTConfig) -> dict:
    d, h, hd = cfg.hidden_size, cfg.num_heads, cfg.head_dim
    dense = _linear(reader, name, d, d)
    return {"kernel": dense["kernel"].reshape(d, h, hd), "bias": dense["bias"].reshape(h, hd)}


def _heads_out(reader, name: str, cfg: ViTConfig) -> dict:
    d, h, hd = cfg.hidden_size, cfg.num_heads, cfg.head_dim
    dense = _linear(reader, name, d, d)
    return {"kernel": dense["kernel"].reshape(h, hd, d), "bias": dense["bias"]}


def _patch_projection(reader, name: str, cfg: ViTConfig) -> dict:
    d, p = cfg.hidden_size, cfg.patch_size
    weight = reader.take(f"{name}.weight", (d, NUM_CHANNELS, p, p))
    return {"kernel": weight.reshape(d, -1).T, "bias": reader.take(f"{name}.bias", (d,))}


def _dinov2_params(reader: hf.TensorReader, cfg: ViTConfig) -> dict:
    d = cfg.hidden_size
    # Hub checkpoints use the legacy ViT names; transformers >= 5 modules use q_proj/o_proj.
    names = {
        "query": ("attention.attention.query", "attention.q_proj"),
        "key": ("attention.attention.key", "attention.k_proj"),
        "value": ("attention.attention.value", "attention.v_proj"),
        "out": ("attention.output.dense", "attention.o_proj"),
    }

    def layer(i: int) -> dict:
        prefix = f"encoder.layer.{i}."
        pick = lambda key: _first_present(reader, [prefix + n for n in names[key]])  # noqa: E731
        return {
            "norm1": _norm(reader, prefix + "norm1", d),
            "attention": {
                "query": _heads_in(reader, pick("query"), cfg),
                "key": _heads_in(reader, pick("key"), cfg),
                "value": _heads_in(reader, pick("value"), cfg),
                "out": _heads_out(reader, pick("out"), cfg),
            },
            "layerscale1": reader.take(prefix + "layer_scale1.lambda1", (d,)),
            "norm2": _norm(reader, prefix + "norm2", d),
            "mlp": {
                "fc1": _linear(reader, prefix + "mlp.fc1", d, cfg.mlp_dim),
                "fc2": _linear(reader, prefix + "mlp.fc2", cfg.mlp_dim, d),
            },
            "layerscale2": reader.take(prefix + "layer_scale2.lambda1", (d,)),
        }

    layers = hf.stack_layers(layer, cfg.num_layers)
    # Only used by masked-image-modelling pretraining (HF bool_masked_pos), which this
    # encoder does not do; it has no effect on the features.
    reader.skip("embeddings.mask_token")
    num_positions = 1 + cfg.position_grid**2
    return {
        "embeddings": {
            "projection": _patch_projection(reader, "embeddings.patch_embeddings.projection", cfg),
            "position_embeddings": reader.take("embeddings.position_embeddings", (1, num_positions, d))[0],
            "cls_token": reader.take("embeddings.cls_token", (1, 1, d))[0, 0],
        },
        "encoder": {"layers": layers},
        "post_norm": _norm(reader, "layernorm", d),
    }


def _siglip_params(reader: hf.TensorReader, cfg: ViTConfig, prefix: str) -> dict:
    d = cfg.hidden_size

    def layer(i: int) -> dict:
        p = f"{prefix}encoder.layers.{i}."
        return {
            "norm1": _norm(reader, p + "layer_norm1", d),
            "attention": {
                "query": _heads_in(reader, p + "self_attn.q_proj", cfg),
                "key": _heads_in(reader, p + "self_attn.k_proj", cfg),
                "value": _heads_in(reader, p + "self_attn.v_proj", cfg),
                "out": _heads_out(reader, p + "self_attn.out_proj", cfg),
            },
            "norm2": _norm(reader, p + "layer_norm2", d),
            "mlp": {
                "fc1": _linear(reader, p + "mlp.fc1", d, cfg.mlp_dim),
                "fc2": _linear(reader, p + "mlp.fc2", cfg.mlp_dim, d),
            },
        }

    layers = hf.stack_layers(layer, cfg.num_layers)
    # A non-persistent index buffer (arange) that older checkpoints saved.
    reader.skip(prefix + "embeddings.position_ids")
    params = {
        "embeddings": {
            "projection": _patch_projection(reader, prefix + "embeddings.patch_embedding", cfg),
            "position_embeddings": reader.take(
                prefix + "embeddings.position_embedding.weight", (cfg.position_grid**2, d)
            ),
        },
        "encoder": {"layers": layers},
        "post_norm": _norm(reader, prefix + "post_layernorm", d),
    }
    if cfg.use_head:
        params["head"] = _map_head_params(reader, cfg, prefix + "head.")
    return params


def _map_head_params(reader: hf.TensorReader, cfg: ViTConfig, p: str) -> dict:
    d, h, hd = cfg.hidden_size, cfg.num_heads, cfg.head_dim
    # torch.nn.MultiheadAttention packs q, k, v row-wise into one in_proj matrix.
    in_weight = reader.take(p + "attention.in_proj_weight", (3 * d, d))
    in_bias = reader.take(p + "attention.in_proj_bias", (3 * d,))
    qkv = {
        name: {
            "kernel": in_weight[j * d : (j + 1) * d].T.reshape(d, h, hd),
            "bias": in_bias[j * d : (j + 1) * d].reshape(h, hd),
        }
        for j, name in enumerate(("query", "key", "value"))
    }
    return {
        "probe": reader.take(p + "probe", (1, 1, d))[0, 0],
        "attention": {**qkv, "out": _heads_out(reader, p + "attention.out_proj", cfg)},
        "norm": _norm(reader, p + "layernorm", d),
        "mlp": {
            "fc1": _linear(reader, p + "mlp.fc1", d, cfg.mlp_dim),
            "fc2": _linear(reader, p + "mlp.fc2", cfg.mlp_dim, d),
        },
    }


def _check_architecture(config_json: dict, expected_model_type: str) -> None:
    model_type = config_json.get("model_type")
    if model_type != expected_model_type:
        raise ValueError(
            f"config_json: model_type {model_type!r} does not match the architecture "
            f"(expected {expected_model_type!r})"
        )


@hf.register_architecture("Dinov2Model")
def build_dinov2(config_json: dict, reader: hf.TensorReader) -> tuple[ViT, dict]:
    """HF ``Dinov2Model`` -> (ViT, params)."""
    _check_architecture(config_json, "dinov2")
    cfg = ViTConfig.from_hf(config_json)
    return ViT(cfg), _dinov2_params(reader, cfg)


@hf.register_architecture("SiglipVisionModel")
def build_siglip_vision(config_json: dict, reader: hf.TensorReader) -> tuple[ViT, dict]:
    """HF ``SiglipVisionModel`` -> (ViT, params); with or without the ``vision_model.`` prefix."""
    _check_architecture(config_json, "siglip_vision_model")
    cfg = ViTConfig.from_hf(config_json)
    prefix = "vision_model." if "vision_model.embeddings.patch_embedding.weight" in reader else ""
    return ViT(cfg), _siglip_params(reader, cfg, prefix)


@hf.register_architecture("SiglipModel")
def build_siglip_vision_tower(config_json: dict, reader: hf.TensorReader) -> tuple[ViT, dict]:
    """Vision tower of an HF ``SiglipModel`` -> (ViT, params); the text tower is skipped."""
    _check_architecture(config_json, "siglip")
    cfg = ViTConfig.from_hf(config_json)
    params = _siglip_params(reader, cfg, "vision_model.")
    # The contrastive text tower and logit temperature/bias are not part of the encoder.
    for name in reader.names():
        if name.startswith("text_model."):
            reader.skip(name)
    reader.skip("logit_scale")
    reader.skip("logit_bias")
    return ViT(cfg), params
