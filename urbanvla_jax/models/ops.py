"""Transformer compute written for the layout XLA runs fastest: attention, GELU, the SwiGLU MLP.

All are functions of arrays (the modules own the params; the activations carry logical
sharding names) that compute the textbook formulas; what they choose is the form XLA sees:

* ``attention`` runs heads-major: queries (B, K, G, L, Dh) against keys (B, K, S, Dh), so
  both products are batched matmuls over (B, K) with the contraction on the last axis. The
  token-major form (B, L, K, G, Dh) makes XLA transpose every operand of the backward pass
  (measured 3x slower forward on a CPU at the ``small`` preset's shapes).
* ``gelu`` writes the exact GELU with ``erf``, as torch does: half the cost of ``erfc`` on XLA:CPU.
* ``swiglu`` has a hand-written VJP: the backward pass reuses the forward's gate and up
  activations and produces each gradient with one matmul in the operand layouts the forward
  used, instead of the autodiff graph in which XLA materialises the activation gradient
  transposed (with the SiLU derivative fused into that transposing copy).

Shapes: B batch, L query tokens, S key tokens, H query heads, K key/value heads (H % K == 0),
G = H // K, Dh head width, D model width, F MLP width.
"""
from __future__ import annotations

import math

import flax.linen as nn
import jax
import jax.numpy as jnp

_MLP_AXES = ("batch", "length", "mlp")


def attention(q: jax.Array, k: jax.Array, v: jax.Array, mask: jax.Array | None) -> jax.Array:
    """Softmax(q kᵀ / √Dh) v with grouped-query heads, float32 scores and softmax.

    q (B, L, H, Dh); k, v (B, S, K, Dh); mask ``None`` or bool broadcastable to
    (B, 1, 1, L, S), True where a query may attend to a key. Returns (B, L, H, Dh) in q's
    dtype. Masked scores are filled with the float32 minimum (a finite value), so a query
    with no visible key gets a uniform average instead of NaN.
    """
    batch, length, heads, head_dim = q.shape
    kv_heads = k.shape[2]
    groups = heads // kv_heads
    q = q.reshape(batch, length, kv_heads, groups, head_dim).transpose(0, 2, 3, 1, 4)
    keys = jnp.swapaxes(k, 1, 2).astype(q.dtype)
    values = jnp.swapaxes(v, 1, 2).astype(q.dtype)
    scores = jnp.einsum("bkgld,bksd->bkgls", q, keys, preferred_element_type=jnp.float32)
    scores = scores * (head_dim ** -0.5)
    if mask is not None:
        scores = jnp.where(mask, scores, jnp.finfo(jnp.float32).min)
    probs = jax.nn.softmax(scores, axis=-1).astype(q.dtype)
    out = jnp.einsum("bkgls,bksd->bkgld", probs, values)
    return out.transpose(0, 3, 1, 2, 4).reshape(batch, length, heads, head_dim)


def gelu(x: jax.Array, approximate: bool = False) -> jax.Array:
    """GELU; exact as torch writes it, x/2 (1 + erf(x/√2)), or the tanh approximation.

    The erf form is half the cost of ``jax.nn.gelu``'s exact form (``erfc``) on XLA:CPU and is
    the formula of the PyTorch reference models.
    """
    if approximate:
        return jax.nn.gelu(x, approximate=True)
    return 0.5 * x * (1 + jax.lax.erf(x * (1 / math.sqrt(2))))


@jax.custom_vjp
def swiglu(x: jax.Array, w_gate: jax.Array, w_up: jax.Array, w_down: jax.Array) -> jax.Array:
    """down(silu(x @ w_gate) * (x @ w_up)): x (B, L, D), w_gate / w_up (D, F), w_down (F, D).

    All operands in one dtype (the compute dtype); returns (B, L, D).
    """
    return _swiglu_forward(x, w_gate, w_up, w_down)[0]


def _swiglu_forward(x, w_gate, w_up, w_down):
    gate = nn.with_logical_constraint(jnp.einsum("bld,df->blf", x, w_gate), _MLP_AXES)
    up = nn.with_logical_constraint(jnp.einsum("bld,df->blf", x, w_up), _MLP_AXES)
    hidden = jax.nn.silu(gate) * up
    return jnp.einsum("blf,fd->bld", hidden, w_down), (x, gate, up, w_gate, w_up, w_down)


def _swiglu_backward(residuals, grad_out):
    x, gate, up, w_gate, w_up, w_down = residuals
    sigmoid = jax.nn.sigmoid(gate)
    silu = gate * sigmoid
    grad_hidden = nn.with_logical_constraint(jnp.einsum("bld,fd->blf", grad_out, w_down), _MLP_AXES)
    grad_w_down = jnp.einsum("blf,bld->fd", silu * up, grad_out)
    grad_up = grad_hidden * silu
    # d silu(g) / dg = sigmoid(g) (1 + g (1 - sigmoid(g)))
    grad_gate = grad_hidden * up * (sigmoid * (1 + gate * (1 - sigmoid)))
    grad_x = jnp.einsum("blf,df->bld", grad_gate, w_gate) + jnp.einsum("blf,df->bld", grad_up, w_up)
    grad_w_gate = jnp.einsum("bld,blf->df", x, grad_gate)
    grad_w_up = jnp.einsum("bld,blf->df", x, grad_up)
    return grad_x, grad_w_gate, grad_w_up, grad_w_down


swiglu.defvjp(_swiglu_forward, _swiglu_backward)
