"""Optimizer: regex freezing keeps params bit-identical, lr multipliers, schedule closed forms, NaN skip."""
import math

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from urbanvla_jax.train import optim
from urbanvla_jax.train.state import TrainState


def _opt_config(**kw):
    base = dict(learning_rate=0.1, warmup_steps=0, end_lr_ratio=1.0, weight_decay=0.0,
                b1=0.9, b2=0.95, eps=1e-8, clip_norm=1e9, lr_multipliers=(), freeze=())
    base.update(kw)
    return ml_collections.ConfigDict(base)


def _params():
    rng = np.random.default_rng(0)
    return {
        "visual": {"dinov2": {"kernel": jnp.asarray(rng.normal(size=(4, 3)), jnp.float32),
                              "bias": jnp.asarray(rng.normal(size=(3,)), jnp.float32)},
                   "projector": {"kernel": jnp.asarray(rng.normal(size=(3, 2)), jnp.float32)}},
        "llm": {"kernel": jnp.asarray(rng.normal(size=(2, 2)), jnp.float32)},
    }


def _jitted(tx):
    return jax.jit(lambda state, grads, loss: optim.apply_gradients(state, grads, loss, tx))


def test_labels_first_match_and_freeze_precedence():
    labels = optim.param_labels(_params(), (("projector", 2.0), ("^visual/", 3.0)), ("dinov2/bias$",))
    assert labels == {
        "visual": {"dinov2": {"kernel": "lr_1", "bias": "frozen"}, "projector": {"kernel": "lr_0"}},
        "llm": {"kernel": "lr_default"},
    }


def test_frozen_params_bit_identical_and_have_no_adam_state():
    params = _params()
    tx = optim.make_optimizer(_opt_config(freeze=(r"^visual/dinov2/.*",)), total_steps=10)
    state = TrainState.create(params, tx.init(params), jax.random.key(0))
    grads = jax.tree.map(lambda p: jnp.full_like(p, 0.3), params)
    step = _jitted(tx)
    for _ in range(3):
        state, _ = step(state, grads, jnp.float32(1.0))
    for name in ("kernel", "bias"):
        np.testing.assert_array_equal(state.params["visual"]["dinov2"][name], params["visual"]["dinov2"][name])
    assert not np.array_equal(state.params["llm"]["kernel"], params["llm"]["kernel"])
    moments = [x for x in jax.tree.leaves(state.opt_state) if np.ndim(x) > 0]
    # Adam mu and nu only for the 2 trainable arrays (3x2 and 2x2).
    assert sorted(x.size for x in moments) == [4, 4, 6, 6]


def test_first_adam_step_is_lr_times_multiplier_times_sign():
    # Bias-corrected Adam's first update is -lr * g / (|g| + eps) = -lr * sign(g).
    params = _params()
    tx = optim.make_optimizer(_opt_config(lr_multipliers=(("^llm/", 0.5),)), total_steps=10)
    state = TrainState.create(params, tx.init(params), jax.random.key(0))
    grads = jax.tree.map(lambda p: jnp.where(jnp.arange(p.size).reshape(p.shape) % 2 == 0, 2.0, -1.0), params)
    new, _ = _jitted(tx)(state, grads, jnp.float32(1.0))
    for path, lr in ((("llm", "kernel"), 0.05), (("visual", "projector", "kernel"), 0.1)):
        old_p, new_p, g = params, new.params, grads
        for k in path:
            old_p, new_p, g = old_p[k], new_p[k], g[k]
        np.testing.assert_allclose(new_p - old_p, -lr * np.sign(g), rtol=1e-5)


def test_warmup_cosine_closed_form():
    schedule = optim.warmup_cosine(1.0, warmup_steps=10, total_steps=110, end_lr_ratio=0.1)
    assert float(schedule(0)) == 0.0
    np.testing.assert_allclose(float(schedule(5)), 0.5, rtol=1e-6)
    np.testing.assert_allclose(float(schedule(10)), 1.0, rtol=1e-6)
    # Halfway through the 100 decay steps: end + (peak - end) * (1 + cos(pi/2)) / 2.
    np.testing.assert_allclose(float(schedule(60)), 0.1 + 0.9 * (1 + math.cos(math.pi / 2)) / 2, rtol=1e-5)
    np.testing.assert_allclose(float(schedule(110)), 0.1, rtol=1e-5)


def test_non_finite_loss_or_grad_skips_update_and_counts():
    params = _params()
    tx = optim.make_optimizer(_opt_config(), total_steps=10)
    state = TrainState.create(params, tx.init(params), jax.random.key(0))
    grads = jax.tree.map(jnp.ones_like, params)
    one_entry = lambda value: jax.tree.map(lambda g: g.at[(0,) * g.ndim].set(value), grads)  # noqa: E731
    step = _jitted(tx)
    skipped, metrics = step(state, one_entry(jnp.nan), jnp.float32(1.0))
    skipped, metrics = step(skipped, one_entry(-jnp.inf), jnp.float32(1.0))
    # Finite, but the squares overflow float32: no usable norm to clip by.
    skipped, metrics = step(skipped, one_entry(3e19), jnp.float32(1.0))
    skipped, metrics = step(skipped, grads, jnp.float32(jnp.inf))
    for a, b in zip(jax.tree.leaves((skipped.params, skipped.opt_state)),
                    jax.tree.leaves((state.params, state.opt_state))):
        np.testing.assert_array_equal(a, b)
    assert int(skipped.skipped) == 4 and int(skipped.step) == 4 and int(metrics["skipped"]) == 4
    # A large but representable norm is an ordinary, clipped step.
    moved, metrics = step(skipped, one_entry(1e18), jnp.float32(1.0))
    assert int(metrics["skipped"]) == 4 and float(metrics["grad_norm"]) > 1e18
    assert not np.array_equal(moved.params["llm"]["kernel"], state.params["llm"]["kernel"])


def test_a_non_finite_update_of_finite_gradients_is_skipped():
    params = _params()
    tx = optim.make_optimizer(_opt_config(learning_rate=float("inf")), total_steps=10)
    state = TrainState.create(params, tx.init(params), jax.random.key(0))
    new, metrics = _jitted(tx)(state, jax.tree.map(jnp.ones_like, params), jnp.float32(1.0))
    for a, b in zip(jax.tree.leaves((new.params, new.opt_state)), jax.tree.leaves((state.params, state.opt_state))):
        np.testing.assert_array_equal(a, b)
    assert int(metrics["skipped"]) == 1 and float(metrics["update_norm"]) == 0.0
    assert np.isfinite(float(metrics["param_norm"]))


def test_frozen_as_constants_zeroes_their_gradients_and_drops_their_backward_pass():
    # loss = sum(tanh(tanh(x A) B) C) with A and B frozen: only C's weight gradient is left.
    n, d = 64, 128
    rng = np.random.default_rng(0)
    x = rng.normal(size=(n, d)).astype(np.float32)
    params = {"encoder": {"a": rng.normal(0, d ** -0.5, (d, d)).astype(np.float32),
                          "b": rng.normal(0, d ** -0.5, (d, d)).astype(np.float32)},
              "head": {"c": rng.normal(0, d ** -0.5, (d, d)).astype(np.float32)}}

    def loss(p):
        return jnp.sum(jnp.tanh(jnp.tanh(x @ p["encoder"]["a"]) @ p["encoder"]["b"]) @ p["head"]["c"])

    def held(p):
        return loss(optim.frozen_as_constants(p, (r"^encoder/",)))

    grads = jax.jit(jax.grad(held))(params)
    assert all(not np.any(np.asarray(g)) for g in jax.tree.leaves(grads["encoder"]))
    hidden = np.tanh(np.tanh(x.astype(np.float64) @ params["encoder"]["a"]) @ params["encoder"]["b"])
    np.testing.assert_allclose(grads["head"]["c"], hidden.T @ np.ones((n, d)), rtol=1e-4, atol=1e-4)

    # FLOPs (XLA's count): the forward pass is 3 matmuls of 2·n·d² each. Held constant, the
    # backward pass is C's weight gradient alone (1 matmul); in full it adds C's input gradient,
    # B's two and A's weight gradient (4 more). The tanh's are n·d each, 0.4 % of a matmul.
    matmul = 2 * n * d * d
    flops = {name: jax.jit(jax.value_and_grad(fn)).lower(params).cost_analysis()["flops"]
             for name, fn in (("held", held), ("full", loss))}
    np.testing.assert_allclose(flops["held"], 4 * matmul, rtol=0.02)
    np.testing.assert_allclose(flops["full"], 8 * matmul, rtol=0.02)
