"""IQL losses against hand computations, and IQL vs behaviour cloning on a bandit."""
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from urbanvla_jax.train import iql


def test_expectile_loss_hand_values():
    diff = jnp.array([2.0, -2.0, 0.5, 0.0])
    got = iql.expectile_loss(diff, 0.7)
    # τ·d² for d ≥ 0, (1 − τ)·d² for d < 0.
    np.testing.assert_allclose(got, [0.7 * 4.0, 0.3 * 4.0, 0.7 * 0.25, 0.0], rtol=1e-6)


def test_value_loss_uses_min_of_target_twins():
    v = jnp.array([1.0, 0.0])
    target_q = jnp.array([[3.0, 2.0], [-1.0, 4.0]])
    # diffs: min(3,2) − 1 = 1 → 0.7; min(−1,4) − 0 = −1 → 0.3; mean = 0.5.
    np.testing.assert_allclose(iql.value_loss(v, target_q, 0.7), 0.5, rtol=1e-6)


def test_critic_loss_hand_values():
    q = jnp.array([[1.0, 2.0], [0.0, 0.0]])
    reward = jnp.array([1.0, -1.0])
    done = jnp.array([False, True])
    next_v = jnp.array([2.0, 5.0])
    # targets: 1 + 0.5·2 = 2 ; −1 (done).  errors: (1−2)² + (2−2)² = 1 ; 1 + 1 = 2.  mean 1.5
    np.testing.assert_allclose(iql.critic_loss(q, reward, done, next_v, 0.5), 1.5, rtol=1e-6)


def test_awr_weights_and_clip():
    adv = jnp.array([0.0, 1.0, -1.0, 10.0])
    w = iql.awr_weights(adv, beta=3.0, max_weight=100.0)
    np.testing.assert_allclose(w, [1.0, np.exp(3.0), np.exp(-3.0), 100.0], rtol=1e-5)
    np.testing.assert_allclose(iql.awr_saturation(adv, 3.0, 100.0), 0.25)
    assert np.isfinite(iql.awr_weights(jnp.array([1e6]), 3.0)).all()


def test_awr_policy_loss_hand_values():
    weights = jnp.array([2.0, 0.5])
    action = jnp.array([[[1.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]]])
    predicted = jnp.array([[[0.0, 0.0, 0.0]], [[1.0, 1.0, 0.0]]])
    # ||Δ||² = 1 and 2 → mean(2·1, 0.5·2) = 1.5
    np.testing.assert_allclose(iql.awr_policy_loss(weights, action, predicted), 1.5, rtol=1e-6)


def test_polyak_update():
    out = iql.polyak_update({"w": jnp.array([0.0, 10.0])}, {"w": jnp.array([1.0, 0.0])}, 0.1)
    np.testing.assert_allclose(out["w"], [0.1, 9.0], rtol=1e-6)


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="expectile"):
        iql.IQLConfig(expectile=1.5)


class _Bandit(nn.Module):
    """Twin Q(s, a), V(s) and a deterministic policy π(s) for the bandit test."""

    @nn.compact
    def __call__(self, s, a):
        sa = jnp.concatenate([s, a], axis=-1)
        q = jnp.stack(
            [nn.Dense(1)(nn.tanh(nn.Dense(32)(sa)))[..., 0] for _ in range(2)], axis=-1
        )
        v = nn.Dense(1, name="v")(s)[..., 0]
        pi = nn.Dense(2, name="pi")(s)
        return q, v, pi


def _bandit_data():
    """Two contexts; per context a good (r = 1) and a bad (r = 0) action, equally often."""
    s = np.array([[1, 0], [1, 0], [0, 1], [0, 1]], np.float32)
    a = np.array([[1, 0], [-1, 0], [0, 1], [0, -1]], np.float32)
    r = np.array([1, 0, 1, 0], np.float32)
    return jnp.asarray(s), jnp.asarray(a), jnp.asarray(r)


def _train(use_iql: bool, steps: int = 3000):
    cfg = iql.IQLConfig(expectile=0.7, beta=3.0, discount=0.99, target_update_rate=0.05)
    s, a, r = _bandit_data()
    done = jnp.ones_like(r)
    model = _Bandit()
    params = model.init(jax.random.key(0), s, a)["params"]
    opt = optax.adam(1e-2)

    def loss_fn(params, target):
        q, v, pi = model.apply({"params": params}, s, a)
        target_q, _, _ = model.apply({"params": target}, s, a)
        if use_iql:
            return iql.iql_losses(
                q=q, target_q=target_q, v=v, next_v=v, reward=r, done=done,
                action=a, predicted_action=pi, config=cfg,
            ).total
        return jnp.mean(jnp.sum(jnp.square(pi - a), axis=-1))

    def step(carry, _):
        params, target, opt_state = carry
        grads = jax.grad(loss_fn)(params, target)
        updates, opt_state = opt.update(grads, opt_state)
        params = optax.apply_updates(params, updates)
        target = iql.polyak_update(target, params, cfg.target_update_rate)
        return (params, target, opt_state), None

    (params, _, _), _ = jax.lax.scan(step, (params, params, opt.init(params)), None, steps)
    _, v, pi = model.apply({"params": params}, s, a)
    return np.asarray(v), np.asarray(pi)


def test_iql_picks_good_actions_where_bc_averages():
    tau, beta = 0.7, 3.0
    v_iql, pi_iql = _train(use_iql=True)
    _, pi_bc = _train(use_iql=False)
    # With Q ∈ {0, 1} at equal frequency, the τ-expectile of Q is τ (closed form).
    np.testing.assert_allclose(v_iql, tau, atol=0.03)
    # AWR optimum: (w_good·g + w_bad·b) / (w_good + w_bad), b = −g,
    # w_good = exp(β(1 − τ)), w_bad = exp(−βτ).
    w_good, w_bad = np.exp(beta * (1 - tau)), np.exp(-beta * tau)
    along_good = (w_good - w_bad) / (w_good + w_bad)
    good = np.array([[1, 0], [1, 0], [0, 1], [0, 1]], np.float32)
    np.testing.assert_allclose(pi_iql, along_good * good, atol=0.03)
    np.testing.assert_allclose(pi_bc, 0.0, atol=0.03)


def _iql_batch(model_config, batch_size=2, num_tokens=6, seed=0):
    """A random IQL batch with all inputs valid (shapes as in the data.pipeline docstring)."""
    from urbanvla_jax.models.urbanvla import dummy_inputs

    rng = np.random.default_rng(seed)
    state = dummy_inputs(model_config, batch_size, num_tokens)
    state["images"] = rng.integers(0, 255, state["images"].shape, dtype=np.uint8)
    state["tokens"] = rng.integers(0, 100, state["tokens"].shape, dtype=np.int32)
    batch = dict(state)
    batch.update({"next_" + k: v for k, v in state.items()})
    batch["next_images"] = rng.integers(0, 255, state["images"].shape, dtype=np.uint8)
    n = model_config.num_waypoints
    batch["action"] = rng.normal(size=(batch_size, n, 3)).astype(np.float32)
    batch["reward"] = np.array([0.5, -1.0][:batch_size], np.float32)
    batch["done"] = np.array([False, True][:batch_size])
    return batch


_FREEZE = (r"^target_q_head/", r"^visual/encoder/")


@functools.cache
def _iql_setup(target_update_rate=0.25):
    """(model, initial state, jitted IQL step), built once for all step tests.

    Compiled at XLA's lowest backend optimisation level: these tests check values, not speed,
    and the tiny model's two forwards + gradient compile several times faster that way.
    """
    import ml_collections

    from urbanvla_jax.models import presets
    from urbanvla_jax.models.urbanvla import UrbanVLA, init_params
    from urbanvla_jax.train import optim
    from urbanvla_jax.train.state import TrainState

    model = UrbanVLA(presets.tiny())
    init = jax.jit(lambda rng: init_params(model, rng), compiler_options={"xla_backend_optimization_level": 0})
    params = iql.with_target_q(nn.unbox(init(jax.random.key(0))))
    opt_cfg = ml_collections.ConfigDict(dict(
        learning_rate=1e-3, warmup_steps=0, end_lr_ratio=1.0, weight_decay=0.0, b1=0.9, b2=0.99,
        eps=1e-8, clip_norm=1.0, lr_multipliers=(), freeze=_FREEZE,
    ))
    tx = optim.make_optimizer(opt_cfg, 10)
    state = TrainState.create(params, tx.init(params), jax.random.key(1))
    step = jax.jit(
        iql.make_iql_step(model, tx, iql.IQLConfig(target_update_rate=target_update_rate)),
        compiler_options={"xla_backend_optimization_level": 0},
    )
    return model, state, step


def test_iql_step_updates_heads_and_polyak_target():
    model, state, step = _iql_setup()
    batch = _iql_batch(model.config)
    new_state, metrics = step(state, batch)
    old, new = state.params, new_state.params
    for key in ("critic", "value", "policy", "weight_saturation", "advantage_mean"):
        assert np.isfinite(metrics[key])
    np.testing.assert_allclose(metrics["loss"], metrics["value"] + metrics["critic"] + metrics["policy"], rtol=1e-5)
    changed = lambda a, b: any(  # noqa: E731
        not np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b))
    )
    assert changed(old["q_head"], new["q_head"]) and changed(old["v_head"], new["v_head"])
    assert changed(old["action_head"], new["action_head"]) and changed(old["llm"], new["llm"])
    assert not changed(old["visual"]["encoder"], new["visual"]["encoder"])
    # target ← 0.75·target + 0.25·q_head (after the update), leaf by leaf.
    for t_old, q_new, t_new in zip(
        jax.tree.leaves(old["target_q_head"]), jax.tree.leaves(new["q_head"]),
        jax.tree.leaves(new["target_q_head"]),
    ):
        np.testing.assert_allclose(t_new, 0.75 * np.asarray(t_old) + 0.25 * np.asarray(q_new), rtol=1e-5, atol=1e-7)


def test_iql_step_skips_non_finite_reward():
    model, state, step = _iql_setup()
    batch = _iql_batch(model.config)
    batch["reward"] = np.array([np.nan, 0.0], np.float32)
    new_state, _ = step(state, batch)
    assert int(new_state.skipped) == 1
    for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(new_state.params)):
        np.testing.assert_array_equal(a, b)
