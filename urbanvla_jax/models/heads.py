"""Output heads on the decoder's hidden states: action (trajectory), twin Q and V (IQL).

The action head reads the hidden state at the action token and predicts the
future timed trajectory, ``N`` egocentric waypoints ``(x, y, yaw)`` (x forward, y left,
metres; yaw counter-clockwise, radians; waypoint i the pose i decisions ahead), each
divided by its own scale: waypoint i's is i / N of the per-dimension scale stored in the
model config (``waypoint_scales``, ``normalize`` / ``denormalize``).
The Q and V heads read the *value state* (hidden state of the last token after a
chosen decoder layer) and, for Q, the flattened normalised trajectory.

Heads compute in float32 whatever the backbone's compute dtype: they are small,
and regression targets and TD values need the mantissa.

Logical axes: the first layer maps ``embed`` -> ``mlp`` (column-parallel over
``tensor``), later layers contract over ``mlp``; a hidden -> hidden kernel cannot
put ``mlp`` on both sides (one mesh axis per array), so its output side is
replicated (``None``).
"""
from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from urbanvla_jax.models import ops

_KERNEL_INIT = nn.initializers.lecun_normal()
_BIAS_INIT = nn.initializers.zeros_init()


def waypoint_scales(scale: Sequence[float] | jax.Array, num_waypoints: int) -> jax.Array:
    """(N, 3) scales of a timed trajectory's waypoints: ``scale`` (3,) (x m, y m, yaw rad) is the
    last waypoint's, waypoint i's is ``scale * i / N`` (how far the robot can be grows with time),
    so that every waypoint's error counts relative to its own spread. ``policy.transforms``
    normalises training targets by the same rule."""
    growth = jnp.arange(1, num_waypoints + 1, dtype=jnp.float32) / num_waypoints
    return growth[:, None] * jnp.asarray(scale, jnp.float32)


def normalize(trajectory: jax.Array, scale: Sequence[float] | jax.Array) -> jax.Array:
    """Metres/radians -> normalised units.

    Args:
      trajectory: (..., N, 3) egocentric timed waypoints (x m, y m, yaw rad).
      scale: (3,) per-dimension scales of the last waypoint (x m, y m, yaw rad; ``waypoint_scales``).
    Returns:
      (..., N, 3) trajectory / waypoint_scales.
    """
    dtype = jnp.result_type(trajectory, jnp.float32)
    return trajectory / waypoint_scales(scale, trajectory.shape[-2]).astype(dtype)


def denormalize(trajectory: jax.Array, scale: Sequence[float] | jax.Array) -> jax.Array:
    """Normalised units -> metres/radians; the inverse of ``normalize``.

    Args:
      trajectory: (..., N, 3) normalised waypoints.
      scale: (3,) per-dimension scales of the last waypoint (x m, y m, yaw rad).
    Returns:
      (..., N, 3) egocentric waypoints (x m, y m, yaw rad).
    """
    dtype = jnp.result_type(trajectory, jnp.float32)
    return trajectory * waypoint_scales(scale, trajectory.shape[-2]).astype(dtype)


def trajectory_mse(
    prediction: jax.Array, target: jax.Array, weights: jax.Array | None = None
) -> jax.Array:
    """Mean squared error between normalised trajectories.

    Args:
      prediction, target: (B, N, 3) normalised trajectories.
      weights: optional (B,) per-sample weights (e.g. 0 for samples without a
        trajectory target); the mean is over weighted samples.
    Returns:
      () float32 mean over samples, waypoints and dimensions.
    """
    per_sample = jnp.mean(jnp.square(prediction - target).astype(jnp.float32), axis=(-2, -1))
    if weights is None:
        return jnp.mean(per_sample)
    weights = weights.astype(jnp.float32)
    return jnp.sum(weights * per_sample) / jnp.maximum(jnp.sum(weights), 1e-6)


def _dense(features: int, axes: tuple[str | None, str | None], name: str, use_bias=True):
    return nn.Dense(
        features,
        use_bias=use_bias,
        dtype=jnp.float32,
        kernel_init=nn.with_logical_partitioning(_KERNEL_INIT, axes),
        bias_init=nn.with_logical_partitioning(_BIAS_INIT, (axes[1],)),
        name=name,
    )


class _MLPTail(nn.Module):
    """GELU -> Dense(hidden) -> GELU -> Dense(out): layers 2 and 3 of a head."""

    hidden: int
    out_features: int
    out_axis: str | None

    @nn.compact
    def __call__(self, h: jax.Array) -> jax.Array:
        h = nn.with_logical_constraint(ops.gelu(h), ("batch", "mlp"))
        h = _dense(self.hidden, ("mlp", None), "dense_1")(h)
        h = ops.gelu(h)
        return _dense(self.out_features, ("mlp", self.out_axis), "dense_2")(h)


class ActionHead(nn.Module):
    """3-layer MLP: hidden state at the action token -> normalised trajectory.

    Attributes:
      num_waypoints: N.
      hidden: width of the two hidden layers.
    """

    num_waypoints: int
    hidden: int

    @nn.compact
    def __call__(self, hidden_state: jax.Array) -> jax.Array:
        """(B, D) hidden state -> (B, N, 3) normalised trajectory."""
        h = _dense(self.hidden, ("embed", "mlp"), "dense_0")(hidden_state.astype(jnp.float32))
        out = _MLPTail(self.hidden, 3 * self.num_waypoints, "action", name="tail")(h)
        return out.reshape(hidden_state.shape[0], self.num_waypoints, 3)

    def predict(self, hidden_state: jax.Array) -> jax.Array:
        """Same as calling the head: (B, D) -> (B, N, 3) normalised trajectory."""
        return self(hidden_state)

    def loss(
        self, hidden_state: jax.Array, target: jax.Array, weights: jax.Array | None = None
    ) -> jax.Array:
        """MSE of the prediction against a (B, N, 3) normalised target; see ``trajectory_mse``."""
        return trajectory_mse(self(hidden_state), target, weights)


class WalkwayHead(nn.Module):
    """Auxiliary perception head (TransFuser-style): the visual tokens -> the walkway fields
    (``sim.walkway.GEOMETRY_FIELDS``, normalised), trained beside the trajectory so that the
    encoders learn where the walkway is from the frames themselves.

    The tokens are pooled by attention (``num_queries`` learned queries, each a softmax over the
    tokens that exist), so that the fields can be read off the tokens that show the walkway's
    edges rather than off the mean of every camera and frame.

    Attributes:
      num_fields: F walkway fields predicted.
      hidden: width of the hidden layers.
      num_queries: attention-pooling queries.
    """

    num_fields: int
    hidden: int
    num_queries: int = 4

    @nn.compact
    def __call__(self, visual: jax.Array, mask: jax.Array) -> jax.Array:
        """(B, S, D) visual tokens and their (B, S) bool mask -> (B, F) normalised fields."""
        visual = visual.astype(jnp.float32)
        logits = _dense(self.num_queries, ("embed", None), "query")(visual)              # (B, S, Q)
        logits = jnp.where(mask[..., None], logits, -1e9)     # finite: a sample with no token stays finite
        weights = jnp.where(mask[..., None], jax.nn.softmax(logits, axis=1), 0.0)
        values = _dense(self.hidden // self.num_queries, ("embed", None), "value")(visual)  # (B, S, V)
        pooled = jnp.einsum("bsq,bsv->bqv", weights, values).reshape(visual.shape[0], -1)
        h = _dense(self.hidden, (None, "mlp"), "dense_0")(pooled)
        return _MLPTail(self.hidden, self.num_fields, None, name="tail")(h)


class _QNetwork(nn.Module):
    """One Q MLP on concat(value state, flattened trajectory), as a split first layer.

    ``concat(s, a) @ W == s @ W_s + a @ W_a``; keeping the two kernels apart lets the
    state side shard over ``embed`` whatever 3N is.
    """

    hidden: int

    @nn.compact
    def __call__(self, value_state: jax.Array, action_flat: jax.Array) -> jax.Array:
        h = _dense(self.hidden, ("embed", "mlp"), "state_dense_0")(value_state)
        h = h + _dense(self.hidden, ("action", "mlp"), "action_dense_0", use_bias=False)(
            action_flat
        )
        return _MLPTail(self.hidden, 1, None, name="tail")(h)[:, 0]


class QHead(nn.Module):
    """Twin Q functions Q_1, Q_2(s, a).

    Attributes:
      hidden: width of the hidden layers of each Q MLP.
    """

    hidden: int

    @nn.compact
    def __call__(self, value_state: jax.Array, action: jax.Array) -> jax.Array:
        """(B, D) value state, (B, N, 3) normalised trajectory -> (B, 2) float32 Q values."""
        state = value_state.astype(jnp.float32)
        action_flat = action.astype(jnp.float32).reshape(action.shape[0], -1)
        q1 = _QNetwork(self.hidden, name="q1")(state, action_flat)
        q2 = _QNetwork(self.hidden, name="q2")(state, action_flat)
        return jnp.stack([q1, q2], axis=-1)

    def predict(self, value_state: jax.Array, action: jax.Array) -> jax.Array:
        """Same as calling the head: (B, 2) Q values."""
        return self(value_state, action)


class VHead(nn.Module):
    """State value V(s): 3-layer MLP on the value state.

    Attributes:
      hidden: width of the hidden layers.
    """

    hidden: int

    @nn.compact
    def __call__(self, value_state: jax.Array) -> jax.Array:
        """(B, D) value state -> (B,) float32 values."""
        h = _dense(self.hidden, ("embed", "mlp"), "dense_0")(value_state.astype(jnp.float32))
        return _MLPTail(self.hidden, 1, None, name="tail")(h)[:, 0]

    def predict(self, value_state: jax.Array) -> jax.Array:
        """Same as calling the head: (B,) values."""
        return self(value_state)
