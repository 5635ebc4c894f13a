"""Optimizer: AdamW, warmup + cosine, global-norm clipping, per-module lr and freezing by regex.

Parameters are addressed by their '/'-joined path in the params pytree (e.g.
``vision/dinov2/layer_0/attn/query/kernel``). Regex tables in the config decide, first match
wins, which learning-rate multiplier a parameter gets and whether it is frozen; frozen
parameters get a zero update and no optimizer state (so they cost no Adam moments).
"""
from __future__ import annotations

import re
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import optax

from urbanvla_jax.pytree import path_to_str
from urbanvla_jax.train.state import TrainState

FROZEN = "frozen"
# Weight decay applies to matrices (leaf names), not to biases, norms' scales or learned vectors.
DECAYED_LEAVES = ("kernel", "embedding")


def param_paths(params):
    """Pytree of the same structure as ``params`` holding each leaf's '/'-joined path."""
    return jax.tree_util.tree_map_with_path(lambda p, _: path_to_str(p), params)


def _check_regexes(name: str, patterns: Sequence[str]) -> list[re.Pattern]:
    compiled = []
    for pattern in patterns:
        try:
            compiled.append(re.compile(pattern))
        except re.error as e:
            raise ValueError(f"optimizer.{name}: invalid regex {pattern!r}: {e}") from None
    return compiled


def param_labels(params, lr_multipliers: Sequence[tuple[str, float]], freeze: Sequence[str]):
    """Label of each parameter: ``"frozen"``, ``"lr_<i>"`` (i-th multiplier rule) or ``"lr_default"``.

    Freezing takes precedence over multipliers.
    """
    frozen = _check_regexes("freeze", freeze)
    multiplied = _check_regexes("lr_multipliers", [p for p, _ in lr_multipliers])

    def label(path: str) -> str:
        if any(r.search(path) for r in frozen):
            return FROZEN
        for i, r in enumerate(multiplied):
            if r.search(path):
                return f"lr_{i}"
        return "lr_default"

    return jax.tree.map(label, param_paths(params))


def trainable_mask(params, freeze: Sequence[str]):
    """Bool pytree: True where the parameter is updated."""
    return jax.tree.map(lambda lab: lab != FROZEN, param_labels(params, (), freeze))


def frozen_as_constants(params, freeze: Sequence[str]):
    """``params`` with every frozen leaf (a ``freeze`` regex matches its path) behind
    ``jax.lax.stop_gradient``.

    A loss of these params has exact-zero gradients for the frozen leaves, and no backward pass
    is traced through a module whose params are all frozen and whose input needs no gradient:
    frozen vision encoders reading images then cost their forward pass only, instead of a
    backward pass whose gradients the optimizer would discard.
    """
    trainable = trainable_mask(params, freeze)
    return jax.tree.map(lambda p, t: p if t else jax.lax.stop_gradient(p), params, trainable)


def warmup_cosine(learning_rate: float, warmup_steps: int, total_steps: int, end_lr_ratio: float):
    """Linear warmup from 0 to ``learning_rate``, then cosine decay to ``end_lr_ratio``·lr."""
    if total_steps < 1:
        raise ValueError(f"total_steps: expected >= 1, got {total_steps}")
    warmup_steps = min(int(warmup_steps), total_steps - 1)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=learning_rate,
        warmup_steps=warmup_steps,
        decay_steps=total_steps,
        end_value=learning_rate * end_lr_ratio,
    )


def learning_rate(config, total_steps: int):
    """The schedule of an ``optimizer`` config as a function of the update count.

    Evaluated at ``count + 1`` so that the first update already moves the params
    (``warmup_cosine`` is 0 at count 0).
    """
    schedule = warmup_cosine(config.learning_rate, config.warmup_steps, total_steps, config.end_lr_ratio)
    return lambda count: schedule(count + 1)


def make_optimizer(config, total_steps: int) -> optax.GradientTransformation:
    """The full gradient transformation from an ``optimizer`` config section.

    Order: zero the frozen gradients (so they do not enter the clipping norm) ->
    clip by global norm -> per-group AdamW whose schedule is scaled by the group's
    multiplier; frozen params map to ``set_to_zero`` and hold no state.
    """
    multipliers = [(str(p), float(m)) for p, m in config.lr_multipliers]
    schedule = learning_rate(config, total_steps)

    def adamw(multiplier: float) -> optax.GradientTransformation:
        return optax.adamw(
            learning_rate=lambda count: multiplier * schedule(count),
            b1=config.b1,
            b2=config.b2,
            eps=config.eps,
            weight_decay=config.weight_decay,
            mask=lambda params: jax.tree.map(
                lambda path: path.rsplit("/", 1)[-1] in DECAYED_LEAVES, param_paths(params)
            ),
        )

    groups = {FROZEN: optax.set_to_zero(), "lr_default": adamw(1.0)}
    groups.update({f"lr_{i}": adamw(m) for i, (_, m) in enumerate(multipliers)})
    labels = lambda params: param_labels(params, multipliers, config.freeze)  # noqa: E731
    frozen = lambda params: jax.tree.map(lambda lab: lab == FROZEN, labels(params))  # noqa: E731
    return optax.chain(
        optax.masked(optax.set_to_zero(), frozen),
        optax.clip_by_global_norm(config.clip_norm),
        optax.multi_transform(groups, labels),
    )


def apply_gradients(
    state: TrainState, grads, loss: jax.Array, tx: optax.GradientTransformation
) -> tuple[TrainState, dict[str, jax.Array]]:
    """One optimizer update, dropped entirely when ``loss``, ``grads`` or the update are non-finite.

    A dropped update leaves params and optimizer state bit-identical (so the learning
    rate schedule does not advance either); ``state.step`` counts every step and
    ``state.skipped`` the dropped ones. Returns the new state and metrics
    (``grad_norm`` of the raw gradients (zero for params the step holds
    constant, see ``frozen_as_constants``), ``update_norm``, ``param_norm``, ``skipped``).

    The gradients count as finite when their global norm is: a NaN or inf anywhere makes the
    norm NaN or inf, and so does a norm beyond float32's range (~1.8e19), which clipping could
    not use either. One norm, computed for the metric anyway, instead of a finiteness
    reduction per leaf, which doubled XLA:CPU's compile time of the update. The update is checked
    the same way (by its norm), so that finite gradients scaled by a non-finite learning rate do
    not reach the params either.
    """
    updates, new_opt_state = tx.update(grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    grad_norm, update_norm = optax.tree.norm(grads), optax.tree.norm(updates)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm) & jnp.isfinite(update_norm)
    keep = lambda new, old: jax.tree.map(lambda n, o: jnp.where(finite, n, o), new, old)  # noqa: E731
    params = keep(new_params, state.params)
    new_state = state.replace(
        params=params,
        opt_state=keep(new_opt_state, state.opt_state),
        step=state.step + 1,
        skipped=state.skipped + (~finite).astype(jnp.int32),
    )
    metrics = {
        "grad_norm": grad_norm,
        "update_norm": jnp.where(finite, update_norm, 0.0),
        "param_norm": optax.tree.norm(params),
        "skipped": new_state.skipped,
    }
    return new_state, metrics
