"""ops.attention, ops.gelu and ops.swiglu against closed forms and the plain autodiff formulas."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import special

from urbanvla_jax.models import ops


def _naive_attention(q, k, v, mask):
    """Per (batch, head) loops in float64 numpy; query head h reads key/value head h // G."""
    b, length, heads, dh = q.shape
    groups = heads // k.shape[2]
    out = np.zeros((b, length, heads, dh))
    for i in range(b):
        for h in range(heads):
            scores = q[i, :, h] @ k[i, :, h // groups].T / math.sqrt(dh)
            if mask is not None:
                scores = np.where(mask[i], scores, -np.inf)
            scores = scores - scores.max(axis=-1, keepdims=True)
            probs = np.exp(scores)
            out[i, :, h] = (probs / probs.sum(axis=-1, keepdims=True)) @ v[i, :, h // groups]
    return out


@pytest.mark.parametrize("heads,kv_heads", [(4, 2), (2, 2), (6, 1)])
def test_attention_matches_per_head_loops(heads, kv_heads):
    rng = np.random.default_rng(0)
    b, length, s, dh = 2, 5, 7, 8
    q = rng.normal(size=(b, length, heads, dh))
    k = rng.normal(size=(b, s, kv_heads, dh))
    v = rng.normal(size=(b, s, kv_heads, dh))
    mask = rng.random((b, length, s)) < 0.7
    mask[:, :, 0] = True  # every query sees a key
    got = ops.attention(*(jnp.asarray(x, jnp.float32) for x in (q, k, v)), jnp.asarray(mask)[:, None, None])
    np.testing.assert_allclose(np.asarray(got), _naive_attention(q, k, v, mask), atol=2e-6, rtol=1e-5)
    unmasked = ops.attention(*(jnp.asarray(x, jnp.float32) for x in (q, k, v)), None)
    np.testing.assert_allclose(np.asarray(unmasked), _naive_attention(q, k, v, None), atol=2e-6, rtol=1e-5)


def test_attention_fully_masked_query_averages_values():
    rng = np.random.default_rng(1)
    q, k, v = (jnp.asarray(rng.normal(size=(1, 3, 2, 4)), jnp.float32) for _ in range(3))
    mask = np.ones((1, 3, 3), bool)
    mask[0, 1] = False
    out = np.asarray(ops.attention(q, k, v, jnp.asarray(mask)[:, None, None]))
    np.testing.assert_allclose(out[0, 1], np.asarray(v)[0].mean(axis=0), atol=1e-6)
    assert np.all(np.isfinite(out))


def test_gelu_closed_forms():
    x = np.linspace(-8.0, 8.0, 401)
    exact = 0.5 * x * (1 + special.erf(x / math.sqrt(2)))
    tanh = 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x**3)))
    np.testing.assert_allclose(np.asarray(ops.gelu(jnp.asarray(x, jnp.float32))), exact, atol=1e-6, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(ops.gelu(jnp.asarray(x, jnp.float32), approximate=True)), tanh,
                               atol=1e-6, rtol=1e-6)


def _plain_swiglu(x, w_gate, w_up, w_down):
    gate = jnp.einsum("bld,df->blf", x, w_gate)
    up = jnp.einsum("bld,df->blf", x, w_up)
    return jnp.einsum("blf,fd->bld", gate * jax.nn.sigmoid(gate) * up, w_down)


def _swiglu_operands(dtype):
    rng = np.random.default_rng(2)
    shapes = [(2, 3, 8), (8, 12), (8, 12), (12, 8)]
    return [jnp.asarray(rng.normal(size=s), dtype) for s in shapes], jnp.asarray(rng.normal(size=(2, 3, 8)), dtype)


def test_swiglu_forward_and_vjp_equal_autodiff_float64():
    with jax.enable_x64(True):
        operands, cotangent = _swiglu_operands(jnp.float64)
        out, vjp = jax.vjp(ops.swiglu, *operands)
        ref_out, ref_vjp = jax.vjp(_plain_swiglu, *operands)
        np.testing.assert_allclose(np.asarray(out), np.asarray(ref_out), rtol=1e-12, atol=1e-12)
        for got, want in zip(vjp(cotangent), ref_vjp(cotangent)):
            np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-11, atol=1e-11)


def test_swiglu_vjp_float32_and_bfloat16_dtypes():
    operands, cotangent = _swiglu_operands(jnp.float32)
    grads = jax.vjp(ops.swiglu, *operands)[1](cotangent)
    ref = jax.vjp(_plain_swiglu, *operands)[1](cotangent)
    for got, want in zip(grads, ref):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)
    low, low_cotangent = _swiglu_operands(jnp.bfloat16)
    low_grads = jax.vjp(ops.swiglu, *low)[1](low_cotangent)
    assert [g.dtype for g in low_grads] == [jnp.bfloat16] * 4
