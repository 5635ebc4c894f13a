"""Qwen2 decoder-only language model (the LLM backbone of UrbanVLA), with a KV cache.

Architecture as Hugging Face ``Qwen2ForCausalLM``: token embeddings, a stack of
pre-norm decoder layers (RMSNorm -> grouped-query attention with half-split RoPE
and q/k/v bias -> residual; RMSNorm -> SwiGLU MLP -> residual), a final RMSNorm
and a tied or untied LM head.

The layer stack is one ``nn.scan`` over a single decoder layer, so parameters are
stacked along a leading ``"layers"`` axis and compile time does not grow with
depth. Per-layer hidden states are scan outputs, which makes the hidden state
after any layer retrievable in HF indexing. The KV cache of the whole stack is a
scan carry that each layer updates in place, so a decode step touches only the
new token's slots.

Shapes: B batch, L new tokens, S cache slots, D ``hidden_size``, H heads,
K key/value heads, Dh ``head_dim``, V vocabulary.
"""
from __future__ import annotations

import dataclasses
from typing import Any, NamedTuple

import flax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from urbanvla_jax.models import hf, ops

_DTYPES = ("float32", "bfloat16", "float16")
_REMAT_POLICIES = {
    "none": None,
    "full": jax.checkpoint_policies.nothing_saveable,
    "dots": jax.checkpoint_policies.dots_with_no_batch_dims_saveable,
}
_INIT_STD = 0.02  # HF initializer_range for Qwen2


@dataclasses.dataclass(frozen=True)
class Qwen2Config:
    """Qwen2 hyper-parameters (HF names in ``from_hf``); params are always float32.

    ``dtype`` is the compute dtype of activations. ``remat`` picks the
    rematerialisation policy of each scanned layer: ``"none"``, ``"full"`` (save
    nothing but layer inputs) or ``"dots"`` (also keep matmul outputs).
    ``unroll_layers`` lays the layer scan out as straight-line code (same params, same
    numerics): no loop and no stacked per-layer buffers, faster for a few small layers
    (the CPU presets), at a compile time that grows with depth (keep it off at 7B).
    """

    vocab_size: int
    hidden_size: int
    intermediate_size: int
    num_layers: int
    num_heads: int
    num_kv_heads: int
    rope_theta: float = 1_000_000.0
    rms_norm_eps: float = 1e-6
    tie_word_embeddings: bool = False
    max_position_embeddings: int = 32768
    dtype: str = "float32"
    remat: str = "none"
    unroll_layers: bool = False

    def __post_init__(self):
        for name in ("vocab_size", "hidden_size", "intermediate_size", "num_layers", "num_heads",
                     "num_kv_heads", "max_position_embeddings"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value <= 0:
                raise ValueError(f"Qwen2Config.{name}: expected a positive int, got {value!r}")
        if self.hidden_size % self.num_heads:
            raise ValueError(
                f"Qwen2Config.hidden_size: expected a multiple of num_heads={self.num_heads}, "
                f"got {self.hidden_size}"
            )
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"Qwen2Config.num_kv_heads: expected a divisor of num_heads={self.num_heads}, "
                f"got {self.num_kv_heads}"
            )
        if self.head_dim % 2:
            raise ValueError(f"Qwen2Config: head_dim must be even for RoPE, got {self.head_dim}")
        if self.dtype not in _DTYPES:
            raise ValueError(f"Qwen2Config.dtype: expected one of {_DTYPES}, got {self.dtype!r}")
        if self.remat not in _REMAT_POLICIES:
            raise ValueError(
                f"Qwen2Config.remat: expected one of {tuple(_REMAT_POLICIES)}, got {self.remat!r}"
            )
        if self.rope_theta <= 0 or self.rms_norm_eps <= 0:
            raise ValueError(
                f"Qwen2Config: rope_theta and rms_norm_eps must be positive, got "
                f"{self.rope_theta} and {self.rms_norm_eps}"
            )

    @property
    def head_dim(self) -> int:
        return self.hidden_size // self.num_heads

    @property
    def compute_dtype(self) -> jnp.dtype:
        return jnp.dtype(self.dtype)

    @classmethod
    def from_hf(cls, config_json: dict) -> Qwen2Config:
        """Reads an HF ``Qwen2Config`` ``config.json`` dict; rejects features we do not implement."""
        required = ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers",
                    "num_attention_heads")
        missing = [key for key in required if key not in config_json]
        if missing:
            raise ValueError(f"config.json: missing Qwen2 keys {missing}")
        hidden_act = config_json.get("hidden_act", "silu")
        if hidden_act != "silu":
            raise ValueError(f"config.json hidden_act: expected 'silu', got {hidden_act!r}")
        if config_json.get("use_sliding_window", False):
            raise ValueError("config.json use_sliding_window: sliding-window attention is not supported")
        rope = config_json.get("rope_parameters") or config_json.get("rope_scaling") or {}
        rope_type = rope.get("rope_type", rope.get("type", "default"))
        if rope_type != "default":
            raise ValueError(f"config.json rope type: expected 'default', got {rope_type!r}")
        rope_theta = rope.get("rope_theta", config_json.get("rope_theta", 1_000_000.0))
        num_heads = config_json["num_attention_heads"]
        hidden_size = config_json["hidden_size"]
        head_dim = config_json.get("head_dim")
        if head_dim is not None and head_dim != hidden_size // num_heads:
            raise ValueError(
                f"config.json head_dim: expected hidden_size // num_attention_heads = "
                f"{hidden_size // num_heads}, got {head_dim}"
            )
        return cls(
            vocab_size=config_json["vocab_size"],
            hidden_size=hidden_size,
            intermediate_size=config_json["intermediate_size"],
            num_layers=config_json["num_hidden_layers"],
            num_heads=num_heads,
            num_kv_heads=config_json.get("num_key_value_heads") or num_heads,
            rope_theta=float(rope_theta),
            rms_norm_eps=float(config_json.get("rms_norm_eps", 1e-6)),
            tie_word_embeddings=bool(config_json.get("tie_word_embeddings", False)),
            max_position_embeddings=config_json.get("max_position_embeddings", 32768),
        )


@flax.struct.dataclass
class KVCache:
    """Fixed-size key/value cache for jit-compiled decoding.

    key, value: (num_layers, B, S, K, Dh) compute dtype, RoPE already applied to keys.
    mask: (B, S) bool, True where a slot holds a valid (non-pad) token.
    index: () int32, the next slot to write.
    """

    key: jax.Array
    value: jax.Array
    mask: jax.Array
    index: jax.Array


def init_cache(config: Qwen2Config, batch_size: int, max_length: int) -> KVCache:
    """An empty cache of ``max_length`` slots for ``batch_size`` sequences."""
    if batch_size <= 0 or max_length <= 0:
        raise ValueError(
            f"init_cache: batch_size and max_length must be positive, got {batch_size} and {max_length}"
        )
    shape = (config.num_layers, batch_size, max_length, config.num_kv_heads, config.head_dim)
    return KVCache(
        key=jnp.zeros(shape, config.compute_dtype),
        value=jnp.zeros(shape, config.compute_dtype),
        mask=jnp.zeros((batch_size, max_length), bool),
        index=jnp.zeros((), jnp.int32),
    )


class Qwen2Output(NamedTuple):
    """Decoder outputs.

    last_hidden_state: (B, L, D) after the final RMSNorm.
    hidden_states: ``num_layers + 1`` arrays (B, L, D) in HF indexing: [0] the input
      embeddings, [i] the output of layer i for 0 < i < num_layers, [num_layers] the
      final-normed output; ``None`` unless requested.
    cache: the updated cache when one was given, else ``None``.
    last_token_states: the same ``num_layers + 1`` states at the last position only, (B, D)
      each; ``None`` unless requested (the per-layer (B, L, D) outputs are then never
      stacked, which at 7B scale is as much memory as the layers' saved activations).
    """

    last_hidden_state: jax.Array
    hidden_states: tuple[jax.Array, ...] | None
    cache: KVCache | None
    last_token_states: tuple[jax.Array, ...] | None = None


def _is_concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _check_shape(name: str, x: Any, expected: tuple[int | None, ...]) -> None:
    shape = tuple(np.shape(x))
    if len(shape) != len(expected) or any(e is not None and s != e for s, e in zip(shape, expected)):
        dims = ["?" if e is None else str(e) for e in expected]
        shown = "(" + ", ".join(dims) + ("," if len(dims) == 1 else "") + ")"
        raise ValueError(f"{name}: expected shape {shown}, got {shape}")


def check_token_ids(input_ids: Any, vocab_size: int, name: str = "input_ids") -> None:
    """Raises ``ValueError`` unless ``input_ids`` is an integer (B, L) array of ids in [0, vocab_size)."""
    _check_shape(name, input_ids, (None, None))
    dtype = jnp.result_type(input_ids)
    if not jnp.issubdtype(dtype, jnp.integer):
        raise ValueError(f"{name}: expected an integer dtype, got {dtype}")
    if _is_concrete(input_ids) and np.size(input_ids):
        ids = np.asarray(input_ids)
        lo, hi = int(ids.min()), int(ids.max())
        if lo < 0 or hi >= vocab_size:
            raise ValueError(f"{name}: token ids must lie in [0, {vocab_size}), got values in [{lo}, {hi}]")


class RMSNorm(nn.Module):
    """Root-mean-square norm over the last axis, computed in float32 (HF Qwen2RMSNorm)."""

    eps: float
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        scale = self.param(
            "scale", nn.with_logical_partitioning(nn.initializers.ones, ("norm",)), (x.shape[-1],),
            jnp.float32,
        )
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(jnp.square(x32), axis=-1, keepdims=True) + self.eps)
        return scale.astype(self.dtype) * normed.astype(self.dtype)


def rope_tables(positions: jax.Array, head_dim: int, theta: float) -> tuple[jax.Array, jax.Array]:
    """cos and sin of rotary angles, (B, L, 1, Dh) float32, halves repeated (HF layout)."""
    inv_freq = 1.0 / (theta ** (jnp.arange(0, head_dim, 2, dtype=jnp.float32) / head_dim))
    angles = positions.astype(jnp.float32)[..., None] * inv_freq
    angles = jnp.concatenate([angles, angles], axis=-1)[:, :, None, :]
    return jnp.cos(angles), jnp.sin(angles)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotates (B, L, heads, Dh) ``x`` by half-split RoPE, in float32, back to x's dtype."""
    x32 = x.astype(jnp.float32)
    first, second = jnp.split(x32, 2, axis=-1)
    rotated = jnp.concatenate([-second, first], axis=-1)
    return (x32 * cos + rotated * sin).astype(x.dtype)


def _kernel_param(module: nn.Module, names: tuple[str, ...], shape: tuple[int, ...]) -> jax.Array:
    """``module``'s float32 "kernel" param: HF's normal(0.02) init, logical axis ``names``."""
    init = nn.with_logical_partitioning(nn.initializers.normal(_INIT_STD), names)
    return module.param("kernel", init, shape, jnp.float32)


class Projection(nn.Module):
    """Linear map contracting x's last ``len(kernel_names) - len(features)`` axes into ``features``.

    Kernel (in_dims..., features...) and optional bias (features...) are float32 params
    with logical names; the product runs in ``dtype``.
    """

    features: tuple[int, ...]
    kernel_names: tuple[str, ...]
    bias_names: tuple[str, ...] | None
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        contracted = len(self.kernel_names) - len(self.features)
        kernel = _kernel_param(self, self.kernel_names, x.shape[x.ndim - contracted:] + tuple(self.features))
        y = jnp.tensordot(x.astype(self.dtype), kernel.astype(self.dtype), axes=contracted)
        if self.bias_names is not None:
            bias = self.param("bias", nn.with_logical_partitioning(nn.initializers.zeros, self.bias_names),
                              tuple(self.features), jnp.float32)
            y = y + bias.astype(self.dtype)
        return y


class Attention(nn.Module):
    """Grouped-query self-attention with RoPE and an optional per-layer KV cache."""

    config: Qwen2Config

    @nn.compact
    def __call__(self, x, mask, cos, sin, kv_cache, layer_index, cache_index):
        """x (B, L, D); mask (B, 1, 1, L, S) bool.

        kv_cache: ``None`` or the whole stack's (key, value), each (num_layers, B, S, K, Dh);
        this layer writes its new keys/values at ``[layer_index, :, cache_index]`` in place
        (the stack is a scan carry, so decoding never copies the full cache).
        Returns (B, L, D) and the updated kv_cache.
        """
        cfg = self.config
        dtype = cfg.compute_dtype
        heads, kv_heads, head_dim = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        q = Projection((heads, head_dim), ("embed", "heads", "head_dim"), ("heads", "head_dim"), dtype,
                       name="q_proj")(x)
        k = Projection((kv_heads, head_dim), ("embed", "kv_heads", "head_dim"), ("kv_heads", "head_dim"),
                       dtype, name="k_proj")(x)
        v = Projection((kv_heads, head_dim), ("embed", "kv_heads", "head_dim"), ("kv_heads", "head_dim"),
                       dtype, name="v_proj")(x)
        q = nn.with_logical_constraint(apply_rope(q, cos, sin), ("batch", "length", "heads", "head_dim"))
        k = nn.with_logical_constraint(apply_rope(k, cos, sin), ("batch", "length", "kv_heads", "head_dim"))
        v = nn.with_logical_constraint(v, ("batch", "length", "kv_heads", "head_dim"))

        if kv_cache is None:
            keys, values = k, v
        else:
            start = (layer_index, 0, cache_index, 0, 0)
            kv_cache = tuple(
                jax.lax.dynamic_update_slice(stack, new[None].astype(stack.dtype), start)
                for stack, new in zip(kv_cache, (k, v))
            )
            keys, values = (jax.lax.dynamic_index_in_dim(stack, layer_index, 0, keepdims=False)
                            for stack in kv_cache)
        keys = nn.with_logical_constraint(keys, ("batch", "kv_length", "kv_heads", "head_dim"))
        values = nn.with_logical_constraint(values, ("batch", "kv_length", "kv_heads", "head_dim"))

        out = ops.attention(q, keys, values, mask)
        out = nn.with_logical_constraint(out, ("batch", "length", "heads", "head_dim"))
        out = Projection((cfg.hidden_size,), ("heads", "head_dim", "embed"), None, dtype, name="o_proj")(out)
        return out, kv_cache


class Kernel(nn.Module):
    """A float32 kernel param of the given shape and logical names, cast to ``dtype``."""

    shape: tuple[int, ...]
    names: tuple[str, ...]
    dtype: jnp.dtype

    @nn.compact
    def __call__(self) -> jax.Array:
        return _kernel_param(self, self.names, self.shape).astype(self.dtype)


class MLP(nn.Module):
    """SwiGLU feed-forward: down(silu(gate(x)) * up(x)), with the hand-written VJP of ``ops.swiglu``."""

    config: Qwen2Config

    @nn.compact
    def __call__(self, x):
        cfg = self.config
        dtype = cfg.compute_dtype
        d, f = cfg.hidden_size, cfg.intermediate_size
        w_gate = Kernel((d, f), ("embed", "mlp"), dtype, name="gate_proj")()
        w_up = Kernel((d, f), ("embed", "mlp"), dtype, name="up_proj")()
        w_down = Kernel((f, d), ("mlp", "embed"), dtype, name="down_proj")()
        return ops.swiglu(x.astype(dtype), w_gate, w_up, w_down)


class DecoderLayer(nn.Module):
    """One pre-norm Qwen2 block, written as an ``nn.scan`` body over layers."""

    config: Qwen2Config

    @nn.compact
    def __call__(self, carry, layer_index, mask, cos, sin, cache_index, collect):
        """carry (x (B, L, D), kv_cache or None); returns (carry, per-layer output).

        collect: what the layer emits for stacking, ``"none"`` (None), ``"all"`` (x) or
        ``"last_token"`` (x[:, -1], (B, D)).
        """
        cfg = self.config
        x, kv_cache = carry
        attn, kv_cache = Attention(cfg, name="self_attn")(
            RMSNorm(cfg.rms_norm_eps, cfg.compute_dtype, name="input_layernorm")(x),
            mask, cos, sin, kv_cache, layer_index, cache_index,
        )
        x = x + attn
        x = x + MLP(cfg, name="mlp")(
            RMSNorm(cfg.rms_norm_eps, cfg.compute_dtype, name="post_attention_layernorm")(x)
        )
        x = nn.with_logical_constraint(x, ("batch", "length", "embed"))
        emitted = x if collect == "all" else x[:, -1] if collect == "last_token" else None
        return (x, kv_cache), emitted


def _layer_stack(config: Qwen2Config) -> type[nn.Module]:
    """DecoderLayer scanned over ``num_layers``, optionally rematerialised."""
    layer = DecoderLayer
    policy = _REMAT_POLICIES[config.remat]
    if config.remat != "none":
        # Argument 7 (counting self) is the Python string ``collect``.
        layer = nn.remat(layer, policy=policy, prevent_cse=False, static_argnums=(7,))
    return nn.scan(
        layer,
        variable_axes={"params": 0},
        split_rngs={"params": True},
        in_axes=(0, nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast, nn.broadcast),
        length=config.num_layers,
        unroll=config.num_layers if config.unroll_layers else 1,
        metadata_params={nn.PARTITION_NAME: "layers"},
    )


class LMHead(nn.Module):
    """Untied output projection D -> V; float32 logits from compute-dtype operands."""

    vocab_size: int
    dtype: jnp.dtype

    @nn.compact
    def __call__(self, hidden: jax.Array) -> jax.Array:
        kernel = self.param(
            "kernel", nn.with_logical_partitioning(nn.initializers.normal(_INIT_STD), ("embed", "vocab")),
            (hidden.shape[-1], self.vocab_size), jnp.float32,
        )
        return jnp.einsum("bld,dv->blv", hidden, kernel.astype(self.dtype), preferred_element_type=jnp.float32)


class Qwen2Model(nn.Module):
    """Embeddings, decoder stack, final norm and LM head (usable as a submodule)."""

    config: Qwen2Config

    def setup(self):
        cfg = self.config
        self.embed_tokens = nn.Embed(
            cfg.vocab_size, cfg.hidden_size, dtype=cfg.compute_dtype, param_dtype=jnp.float32,
            embedding_init=nn.with_logical_partitioning(nn.initializers.normal(_INIT_STD), ("vocab", "embed")),
        )
        self.layers = _layer_stack(cfg)(cfg)
        self.norm = RMSNorm(cfg.rms_norm_eps, cfg.compute_dtype)
        if not cfg.tie_word_embeddings:
            self.lm_head = LMHead(cfg.vocab_size, cfg.compute_dtype)

    def embed(self, input_ids: jax.Array) -> jax.Array:
        """Token embeddings (B, L, D) in the compute dtype of int ids (B, L) in [0, vocab_size)."""
        check_token_ids(input_ids, self.config.vocab_size)
        embeds = self.embed_tokens(jnp.asarray(input_ids, jnp.int32))
        return nn.with_logical_constraint(embeds, ("batch", "length", "embed"))

    def __call__(
        self,
        inputs_embeds: jax.Array,
        attention_mask: jax.Array,
        positions: jax.Array | None = None,
        cache: KVCache | None = None,
        return_hidden_states: bool = False,
        return_last_token_states: bool = False,
    ) -> Qwen2Output:
        """Runs the decoder on (B, L, D) embeddings.

        attention_mask: (B, L) bool, False at pad tokens (their outputs are unspecified).
        positions: (B, L) int RoPE positions; default ``cumsum(mask) - 1`` continued after
          the valid tokens already in ``cache``.
        cache: if given, the L tokens are written at slots ``cache.index ...`` and attend to
          every valid cached slot before them. Overflowing the cache raises when
          ``cache.index`` is concrete; under jit the caller sizes the cache.
        return_hidden_states / return_last_token_states: fill ``Qwen2Output.hidden_states``
          (every layer's (B, L, D)) / ``last_token_states`` (every layer's (B, D) at L - 1).
        """
        cfg = self.config
        _check_shape("inputs_embeds", inputs_embeds, (None, None, cfg.hidden_size))
        batch, length = inputs_embeds.shape[:2]
        _check_shape("attention_mask", attention_mask, (batch, length))
        if positions is not None:
            _check_shape("positions", positions, (batch, length))
        mask = jnp.asarray(attention_mask).astype(bool)

        if cache is None:
            key_mask = mask
            query_slot = jnp.arange(length)
            key_slot = jnp.arange(length)
            cache_index = jnp.zeros((), jnp.int32)
            prior_tokens = jnp.zeros((batch,), jnp.int32)
            kv_cache = None
        else:
            self._check_cache(cache, batch, length)
            cache_index = cache.index
            key_mask = jax.lax.dynamic_update_slice(cache.mask, mask, (0, cache_index))
            query_slot = cache_index + jnp.arange(length)
            key_slot = jnp.arange(cache.mask.shape[1])
            prior_tokens = jnp.sum(cache.mask, axis=-1, dtype=jnp.int32)
            kv_cache = (cache.key, cache.value)

        if positions is None:
            positions = prior_tokens[:, None] + jnp.cumsum(mask, axis=-1, dtype=jnp.int32) - 1
            positions = jnp.maximum(positions, 0)
        cos, sin = rope_tables(positions, cfg.head_dim, cfg.rope_theta)
        causal = key_slot[None, :] <= query_slot[:, None]
        full_mask = (causal[None] & key_mask[:, None, :])[:, None, None]

        x = nn.with_logical_constraint(inputs_embeds.astype(cfg.compute_dtype), ("batch", "length", "embed"))
        collect = "all" if return_hidden_states else "last_token" if return_last_token_states else "none"
        (x, kv_cache), per_layer = self.layers(
            (x, kv_cache), jnp.arange(cfg.num_layers), full_mask, cos, sin, cache_index, collect
        )
        last = self.norm(x)

        hidden_states = last_token_states = None
        if collect != "none":
            after_layers = tuple(per_layer[i] for i in range(cfg.num_layers - 1))
            embedded = inputs_embeds.astype(cfg.compute_dtype)
            if collect == "all":
                hidden_states = (embedded,) + after_layers + (last,)
                if return_last_token_states:
                    last_token_states = tuple(h[:, -1] for h in hidden_states)
            else:
                last_token_states = (embedded[:, -1],) + after_layers + (last[:, -1],)
        new_cache = None
        if cache is not None:
            new_cache = KVCache(key=kv_cache[0], value=kv_cache[1], mask=key_mask, index=cache_index + length)
        return Qwen2Output(last_hidden_state=last, hidden_states=hidden_states, cache=new_cache,
                           last_token_states=last_token_states)

    def logits(self, hidden: jax.Array) -> jax.Array:
        """LM-head logits (B, L, V) float32 of (B, L, D) final-normed hidden states."""
        cfg = self.config
        _check_shape("hidden", hidden, (None, None, cfg.hidden_size))
        hidden = hidden.astype(cfg.compute_dtype)
        if cfg.tie_word_embeddings:
            table = self.embed_tokens.embedding.astype(cfg.compute_dtype)
            logits = jnp.einsum("bld,vd->blv", hidden, table, preferred_element_type=jnp.float32)
        else:
            logits = self.lm_head(hidden)
        return nn.with_logical_constraint(logits, ("batch", "length", "vocab"))

    def _check_cache(self, cache: KVCache, batch: int, length: int) -> None:
        cfg = self.config
        _check_shape("cache.key", cache.key, (cfg.num_layers, batch, None, cfg.num_kv_heads, cfg.head_dim))
        slots = cache.key.shape[2]
        _check_shape("cache.value", cache.value, cache.key.shape)
        _check_shape("cache.mask", cache.mask, (batch, slots))
        if _is_concrete(cache.index) and int(cache.index) + length > slots:
            raise ValueError(
                f"cache: writing {length} tokens at slot {int(cache.index)} overflows its {slots} slots"
            )


class Qwen2ForCausalLM(nn.Module):
    """HF ``Qwen2ForCausalLM`` equivalent: token ids -> float32 logits."""

    config: Qwen2Config

    @nn.compact
    def __call__(self, input_ids: jax.Array, attention_mask: jax.Array | None = None, *,
                 return_hidden_states: bool = False):
        """input_ids (B, L) int in [0, V); attention_mask (B, L) bool/int, default all valid.

        Returns logits (B, L, V) float32, or ``(logits, hidden_states)`` (HF indexing).
        """
        check_token_ids(input_ids, self.config.vocab_size)
        if attention_mask is None:
            attention_mask = jnp.ones(np.shape(input_ids), bool)
        _check_shape("attention_mask", attention_mask, np.shape(input_ids))
        model = Qwen2Model(self.config, name="model")
        out = model(model.embed(input_ids), attention_mask, return_hidden_states=return_hidden_states)
        logits = model.logits(out.last_hidden_state)
        return (logits, out.hidden_states) if return_hidden_states else logits


def _hf_layer_tensors(reader: hf.TensorReader, cfg: Qwen2Config, i: int) -> dict:
    """Layer ``i`` of an HF checkpoint as our (unstacked) DecoderLayer params."""
    d, h, k, dh, f = cfg.hidden_size, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim, cfg.intermediate_size
    prefix = f"model.layers.{i}."

    def projection(name, heads):
        kernel = reader.take(f"{prefix}self_attn.{name}.weight", (d, heads * dh), transpose=True)
        bias = reader.take(f"{prefix}self_attn.{name}.bias", (heads * dh,))
        return {"kernel": kernel.reshape(d, heads, dh), "bias": bias.reshape(heads, dh)}

    def linear(name, shape):
        return {"kernel": reader.take(f"{prefix}mlp.{name}.weight", shape, transpose=True)}

    return {
        "input_layernorm": {"scale": reader.take(f"{prefix}input_layernorm.weight", (d,))},
        "post_attention_layernorm": {"scale": reader.take(f"{prefix}post_attention_layernorm.weight", (d,))},
        "self_attn": {
            "q_proj": projection("q_proj", h),
            "k_proj": projection("k_proj", k),
            "v_proj": projection("v_proj", k),
            "o_proj": {
                "kernel": reader.take(f"{prefix}self_attn.o_proj.weight", (h * dh, d), transpose=True)
                .reshape(h, dh, d)
            },
        },
        "mlp": {
            "gate_proj": linear("gate_proj", (d, f)),
            "up_proj": linear("up_proj", (d, f)),
            "down_proj": linear("down_proj", (f, d)),
        },
    }


def params_from_hf(reader: hf.TensorReader, cfg: Qwen2Config) -> dict:
    """Our ``Qwen2Model`` params (host float32 arrays) from HF ``Qwen2ForCausalLM`` tensors."""
    params = {
        "embed_tokens": {"embedding": reader.take("model.embed_tokens.weight", (cfg.vocab_size, cfg.hidden_size))},
        "layers": hf.stack_layers(lambda i: _hf_layer_tensors(reader, cfg, i), cfg.num_layers),
        "norm": {"scale": reader.take("model.norm.weight", (cfg.hidden_size,))},
    }
    if cfg.tie_word_embeddings:
        # Tied checkpoints may still store the (identical) head; it carries no extra parameter.
        reader.skip("lm_head.weight")
    else:
        params["lm_head"] = {
            "kernel": reader.take("lm_head.weight", (cfg.hidden_size, cfg.vocab_size), transpose=True)
        }
    return params


@hf.register_architecture("Qwen2ForCausalLM")
def build_qwen2_for_causal_lm(config_json: dict, reader: hf.TensorReader):
    """HF builder: ``(Qwen2ForCausalLM(cfg), {"model": params})``, structure checked against init."""
    cfg = Qwen2Config.from_hf(config_json)
    module = Qwen2ForCausalLM(cfg)
    params = {"model": params_from_hf(reader, cfg)}
    dummy = jnp.zeros((1, 1), jnp.int32)
    expected = nn.unbox(jax.eval_shape(module.init, jax.random.key(0), dummy))["params"]
    expected_shapes = jax.tree.map(lambda a: tuple(a.shape), expected)
    got_shapes = jax.tree.map(lambda a: tuple(a.shape), params)
    if expected_shapes != got_shapes:
        raise ValueError(
            f"{reader.source}: converted params do not match the module's parameter tree: "
            f"expected {expected_shapes}, got {got_shapes}"
        )
    return module, params
