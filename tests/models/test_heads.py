"""Heads against a numpy forward pass written here, and the (de)normalisation closed form."""
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.special import erf

from urbanvla_jax.models import heads

D, HIDDEN, N, B = 6, 5, 4, 3


def _gelu(x):
    return 0.5 * x * (1.0 + erf(x / np.sqrt(2.0)))


def _params(tree):
    """Unboxed params as float64 numpy arrays."""
    return jax.tree.map(lambda x: np.asarray(x, np.float64), nn.unbox(tree))


def _tail(p, h):
    h = _gelu(h) @ p["dense_1"]["kernel"] + p["dense_1"]["bias"]
    return _gelu(h) @ p["dense_2"]["kernel"] + p["dense_2"]["bias"]


@pytest.fixture
def inputs():
    rng = np.random.default_rng(0)
    return (
        rng.normal(size=(B, D)).astype(np.float32),
        rng.normal(size=(B, N, 3)).astype(np.float32),
    )


def _perturbed_init(module, *args):
    """The head's parameter tree filled with N(0, 0.5) host values (biases non-zero too)."""
    abstract = nn.unbox(jax.eval_shape(module.init, jax.random.key(1), *args))
    rng = np.random.default_rng(2)
    return jax.tree.map(lambda x: rng.normal(0.0, 0.5, x.shape).astype(np.float32), abstract)


def test_action_head_matches_numpy(inputs):
    state, _ = inputs
    head = heads.ActionHead(num_waypoints=N, hidden=HIDDEN)
    variables = _perturbed_init(head, state)
    p = _params(variables["params"])
    expected = _tail(p["tail"], state @ p["dense_0"]["kernel"] + p["dense_0"]["bias"])
    got = head.apply(variables, state)
    assert got.shape == (B, N, 3) and got.dtype == jnp.float32
    np.testing.assert_allclose(got, expected.reshape(B, N, 3), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(head.apply(variables, state, method="predict"), got)


def test_action_head_loss_is_weighted_mse(inputs):
    state, target = inputs
    head = heads.ActionHead(num_waypoints=N, hidden=HIDDEN)
    variables = _perturbed_init(head, state)
    pred = np.asarray(head.apply(variables, state), np.float64)
    per_sample = ((pred - target) ** 2).mean(axis=(1, 2))
    np.testing.assert_allclose(
        head.apply(variables, state, target, method="loss"), per_sample.mean(), rtol=1e-5
    )
    weights = np.array([1.0, 0.0, 2.0], np.float32)
    np.testing.assert_allclose(
        head.apply(variables, state, target, weights, method="loss"),
        (per_sample[0] + 2 * per_sample[2]) / 3.0,
        rtol=1e-5,
    )


def test_q_head_matches_numpy_concat_mlp(inputs):
    state, action = inputs
    head = heads.QHead(hidden=HIDDEN)
    variables = _perturbed_init(head, state, action)
    p = _params(variables["params"])
    x = np.concatenate([state, action.reshape(B, -1)], axis=1)
    expected = []
    for name in ("q1", "q2"):
        q = p[name]
        # One kernel over the concatenation, as the paper writes it.
        w0 = np.concatenate([q["state_dense_0"]["kernel"], q["action_dense_0"]["kernel"]], axis=0)
        expected.append(_tail(q["tail"], x @ w0 + q["state_dense_0"]["bias"])[:, 0])
    got = head.apply(variables, state, action)
    assert got.shape == (B, 2)
    np.testing.assert_allclose(got, np.stack(expected, axis=1), rtol=1e-5, atol=1e-5)
    assert not np.allclose(got[:, 0], got[:, 1])  # the twins are independent


def test_v_head_matches_numpy(inputs):
    state, _ = inputs
    head = heads.VHead(hidden=HIDDEN)
    variables = _perturbed_init(head, state)
    p = _params(variables["params"])
    expected = _tail(p["tail"], state @ p["dense_0"]["kernel"] + p["dense_0"]["bias"])[:, 0]
    got = head.apply(variables, state)
    assert got.shape == (B,)
    np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-5)


def test_zero_kernels_give_last_bias(inputs):
    """Trivial init: all kernels zero -> every output equals the last layer's bias."""
    state, _ = inputs
    head = heads.VHead(hidden=HIDDEN)
    variables = jax.tree_util.tree_map_with_path(
        lambda path, x: np.full(x.shape, 0.0 if path[-1].key == "kernel" else 0.25, np.float32),
        _perturbed_init(head, state),
    )
    np.testing.assert_allclose(head.apply(variables, state), np.full(B, 0.25), rtol=0)


def test_every_head_param_has_logical_axes(inputs):
    state, action = inputs
    for module, args in (
        (heads.ActionHead(num_waypoints=N, hidden=HIDDEN), (state,)),
        (heads.QHead(hidden=HIDDEN), (state, action)),
        (heads.VHead(hidden=HIDDEN), (state,)),
    ):
        boxed = jax.eval_shape(module.init, jax.random.key(0), *args)["params"]
        leaves = jax.tree.leaves(boxed, is_leaf=lambda x: isinstance(x, nn.Partitioned))
        assert leaves and all(isinstance(x, nn.Partitioned) for x in leaves)


def test_normalize_denormalize_closed_form():
    # The scale is the last waypoint's; waypoint 1 of 2 is divided by half of it.
    scale = (4.0, 2.0, np.pi)
    traj = np.array([[[2.0, -1.0, np.pi / 2], [4.0, 0.5, -np.pi]]], np.float32)
    normed = heads.normalize(traj, scale)
    np.testing.assert_allclose(normed, [[[1.0, -1.0, 1.0], [1.0, 0.25, -1.0]]], rtol=1e-6)
    np.testing.assert_allclose(heads.denormalize(normed, scale), traj, rtol=1e-6)
