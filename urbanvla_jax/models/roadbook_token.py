"""Roadbook token: the roadbook's waypoints as one numeric LLM token.

The paper feeds the roadbook to the LLM as text only, which a pretrained decoder
reads. A decoder trained from scratch (the ``tiny`` and ``small`` presets) does not
learn to read coordinates out of digit tokens in a CPU-sized budget: the default
``small`` run trained on text alone predicted the same trajectory whatever the
route said (README "Results"). This token gives the action token the route's
geometry directly, beside the text (which still carries the next-turn cue and the
destination): an MLP of the R egocentric waypoints, placed between the instruction
text and the action token. ``UrbanVLAConfig.roadbook_waypoints = 0`` (``navfom7b``)
leaves it out, as in the paper.

Logical axes: the first layer is column-parallel (``mlp`` over ``tensor``), the
second maps ``mlp`` -> ``embed``, as in the decoder's own MLPs.
"""
from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from urbanvla_jax.models import ops

_KERNEL_INIT = nn.initializers.lecun_normal()
_BIAS_INIT = nn.initializers.zeros_init()


class RoadbookToken(nn.Module):
    """Linear -> GELU -> Linear from the flattened waypoints to one token.

    Attributes:
      width: D, the LLM width.
      hidden: width of the hidden layer.
      scale_m: metres per unit of the network's input (waypoints / scale_m are O(1)).
    """

    width: int
    hidden: int
    scale_m: float

    @nn.compact
    def __call__(self, waypoints: jax.Array) -> jax.Array:
        """(B, R, 2) egocentric waypoints (x forward, y left, metres) -> (B, 1, D) float32; any
        (B, ...) vector input is flattened the same way (the scene token's (B, F) features)."""
        x = (waypoints.astype(jnp.float32) / self.scale_m).reshape(waypoints.shape[0], -1)
        h = nn.Dense(self.hidden, dtype=jnp.float32, name="dense_0",
                     kernel_init=nn.with_logical_partitioning(_KERNEL_INIT, (None, "mlp")),
                     bias_init=nn.with_logical_partitioning(_BIAS_INIT, ("mlp",)))(x)
        h = ops.gelu(h)
        out = nn.Dense(self.width, dtype=jnp.float32, name="dense_1",
                       kernel_init=nn.with_logical_partitioning(_KERNEL_INIT, ("mlp", "embed")),
                       bias_init=nn.with_logical_partitioning(_BIAS_INIT, ("embed",)))(h)
        return out[:, None, :]
