"""Implicit Q-Learning (Kostrikov et al., 2021) losses for reinforcement fine-tuning.

UrbanVLA's RFT (paper §III-C) keeps the policy's backbone as the state encoder:
the state ``s`` is the stop-gradient hidden state of the last token after
decoder layer ``n``; the action ``a`` is the flattened normalised trajectory
(3N,). Three losses are summed and differentiated once:

* value:  expectile regression of V(s) on min_i Q̄_i(s, a) (target twin Q),
* critic: twin Q(s, a) regressed to r + γ (1 − done) V(s'),
* policy: advantage-weighted regression, mean(min(exp(β A), w_max) ||a − π(s)||²)
  with A = min_i Q̄_i(s, a) − V(s) (paper Eq. 2).

Stop-gradients place each gradient where IQL puts it: V only sees the value
loss, Q only the critic loss, the policy only the weighted regression. Every
function is pure and shape-polymorphic over the batch.
"""
from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import NamedTuple

import jax
import jax.numpy as jnp

from urbanvla_jax.models.urbanvla import UrbanVLA, navigation_keys
from urbanvla_jax.train import optim


@dataclasses.dataclass(frozen=True)
class IQLConfig:
    """IQL hyper-parameters (defaults from the paper / original IQL code)."""

    expectile: float = 0.7
    beta: float = 3.0
    discount: float = 0.99
    max_weight: float = 100.0
    target_update_rate: float = 0.005

    def __post_init__(self):
        if not 0.0 < self.expectile < 1.0:
            raise ValueError(f"expectile must be in (0, 1), got {self.expectile}")
        if not 0.0 <= self.discount <= 1.0:
            raise ValueError(f"discount must be in [0, 1], got {self.discount}")
        if self.max_weight <= 0.0:
            raise ValueError(f"max_weight must be positive, got {self.max_weight}")
        if not 0.0 < self.target_update_rate <= 1.0:
            raise ValueError(f"target_update_rate must be in (0, 1], got {self.target_update_rate}")


def expectile_loss(diff: jax.Array, expectile: float) -> jax.Array:
    """Asymmetric squared loss |τ − 1(diff < 0)| · diff², element-wise (not averaged).

    Args:
      diff: any shape, target − prediction.
      expectile: τ in (0, 1); τ > 0.5 penalises under-estimates more.
    """
    weight = jnp.where(diff < 0, 1.0 - expectile, expectile)
    return weight * jnp.square(diff)


def value_loss(v: jax.Array, target_q: jax.Array, expectile: float) -> jax.Array:
    """Mean expectile loss of V(s) (B,) against min-over-twins target Q (B, 2)."""
    q_min = jax.lax.stop_gradient(jnp.min(target_q, axis=-1))
    return jnp.mean(expectile_loss(q_min - v, expectile))


def td_target(reward: jax.Array, done: jax.Array, next_v: jax.Array, discount: float) -> jax.Array:
    """r + γ (1 − done) V(s'), (B,), with no gradient into V."""
    not_done = 1.0 - done.astype(reward.dtype)
    return reward + discount * not_done * jax.lax.stop_gradient(next_v)


def critic_loss(
    q: jax.Array, reward: jax.Array, done: jax.Array, next_v: jax.Array, discount: float
) -> jax.Array:
    """Twin-Q TD loss: mean over batch of Σ_i (Q_i(s, a) − target)², q (B, 2)."""
    target = td_target(reward, done, next_v, discount)
    return jnp.mean(jnp.sum(jnp.square(q - target[:, None]), axis=-1))


def awr_weights(advantage: jax.Array, beta: float, max_weight: float = 100.0) -> jax.Array:
    """min(exp(β · A), max_weight), element-wise; overflow-safe for large A."""
    return jnp.minimum(jnp.exp(jnp.minimum(beta * advantage, jnp.log(max_weight))), max_weight)


def awr_saturation(advantage: jax.Array, beta: float, max_weight: float = 100.0) -> jax.Array:
    """Fraction of samples whose AWR weight is clipped at ``max_weight`` (scalar)."""
    return jnp.mean(beta * advantage >= jnp.log(max_weight))


def awr_policy_loss(weights: jax.Array, action: jax.Array, predicted: jax.Array) -> jax.Array:
    """mean_b(w_b · ||a_b − π(s_b)||²); action/predicted (B, ...) summed over non-batch axes."""
    sq = jnp.square(action - predicted).reshape(action.shape[0], -1).sum(axis=-1)
    return jnp.mean(jax.lax.stop_gradient(weights) * sq)


class IQLLosses(NamedTuple):
    """Total loss and its parts, plus statistics for logging (all scalars)."""

    total: jax.Array
    value: jax.Array
    critic: jax.Array
    policy: jax.Array
    q_mean: jax.Array
    v_mean: jax.Array
    advantage_mean: jax.Array
    advantage_std: jax.Array
    weight_saturation: jax.Array


def iql_losses(
    *,
    q: jax.Array,
    target_q: jax.Array,
    v: jax.Array,
    next_v: jax.Array,
    reward: jax.Array,
    done: jax.Array,
    action: jax.Array,
    predicted_action: jax.Array,
    config: IQLConfig,
) -> IQLLosses:
    """All three IQL losses from one forward pass.

    Args:
      q: (B, 2) online twin Q(s, a) for the dataset action.
      target_q: (B, 2) Polyak-averaged twin Q̄(s, a).
      v: (B,) V(s); next_v: (B,) V(s').
      reward: (B,) float; done: (B,) bool or float.
      action: (B, N, 3) dataset trajectory (normalised); predicted_action: π(s), same shape.
      config: IQL hyper-parameters.
    """
    l_value = value_loss(v, target_q, config.expectile)
    l_critic = critic_loss(q, reward, done, next_v, config.discount)
    advantage = jax.lax.stop_gradient(jnp.min(target_q, axis=-1) - v)
    weights = awr_weights(advantage, config.beta, config.max_weight)
    l_policy = awr_policy_loss(weights, action, predicted_action)
    return IQLLosses(
        total=l_value + l_critic + l_policy,
        value=l_value,
        critic=l_critic,
        policy=l_policy,
        q_mean=jnp.mean(q),
        v_mean=jnp.mean(v),
        advantage_mean=jnp.mean(advantage),
        advantage_std=jnp.std(advantage),
        weight_saturation=awr_saturation(advantage, config.beta, config.max_weight),
    )


def polyak_update(target, online, rate: float):
    """target ← (1 − rate) · target + rate · online, leaf-wise over matching pytrees."""
    return jax.tree.map(lambda t, o: (1.0 - rate) * t + rate * o, target, online)


# ----------------------------------------------------------------------------- the IQL step

TARGET_Q = "target_q_head"


def with_target_q(params: dict) -> dict:
    """Adds the Polyak target copy of the twin Q head (``target_q_head``) to model params."""
    return {**params, TARGET_Q: jax.tree.map(jnp.copy, params["q_head"])}


def iql_loss(params: dict, model, batch: dict, config: IQLConfig):
    """IQL total loss of one batch and its ``IQLLosses``.

    Args:
      params: UrbanVLA params plus ``target_q_head`` (see ``with_target_q``).
      model: the ``UrbanVLA`` module.
      batch: an IQL batch (keys as in the ``data.pipeline`` module docstring): navigation inputs for s,
        ``next_``-prefixed inputs for s', ``action`` (B, N, 3) normalised, ``reward`` (B,), ``done`` (B,).
    """
    model_params = {k: v for k, v in params.items() if k != TARGET_Q}
    variables = {"params": model_params}
    keys = navigation_keys(model.config)
    nav = model.apply(variables, **{k: batch[k] for k in keys}, method=UrbanVLA.navigate)
    next_nav = model.apply(
        variables, **{k: batch["next_" + k] for k in keys}, method=UrbanVLA.navigate
    )
    state = jax.lax.stop_gradient(nav.value_state)
    next_state = jax.lax.stop_gradient(next_nav.value_state)
    action = batch["action"]
    q = model.apply(variables, state, action, method=UrbanVLA.q_values)
    target_variables = {"params": {**model_params, "q_head": params[TARGET_Q]}}
    target_q = jax.lax.stop_gradient(
        model.apply(target_variables, state, action, method=UrbanVLA.q_values)
    )
    v = model.apply(variables, state, method=UrbanVLA.state_value)
    next_v = model.apply(variables, next_state, method=UrbanVLA.state_value)
    losses = iql_losses(
        q=q, target_q=target_q, v=v, next_v=next_v,
        reward=batch["reward"], done=batch["done"],
        action=action, predicted_action=nav.trajectory, config=config,
    )
    return losses.total, losses


def make_iql_step(model, tx, config: IQLConfig, schedule=None, freeze: Sequence[str] = ()):
    """The pure IQL step ``step(state, batch) -> (state, metrics)`` (jit it with shardings).

    One gradient of the summed IQL losses updates V, Q and the policy (backbone + action
    head, freezing per ``tx``); then the target Q moves by Polyak averaging. ``tx`` must
    freeze ``target_q_head`` (it is written only by the Polyak update). A non-finite
    loss skips the whole update, target included. ``freeze``: the regexes ``tx`` freezes,
    held constant in the gradient (``optim.frozen_as_constants``).
    """
    def step(state, batch):
        state, _ = state.next_rng()
        loss_of = lambda params: iql_loss(optim.frozen_as_constants(params, freeze), model, batch, config)  # noqa: E731
        (loss, losses), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
        skipped_before = state.skipped
        learning_rate = schedule(state.step - state.skipped) if schedule is not None else jnp.zeros(())
        state, opt_metrics = optim.apply_gradients(state, grads, loss, tx)
        updated = state.skipped == skipped_before
        target = polyak_update(state.params[TARGET_Q], state.params["q_head"], config.target_update_rate)
        target = jax.tree.map(lambda n, o: jnp.where(updated, n, o), target, state.params[TARGET_Q])
        state = state.replace(params={**state.params, TARGET_Q: target})
        metrics = {"loss": loss, **losses._asdict(), **opt_metrics, "learning_rate": learning_rate}
        metrics.pop("total")
        return state, metrics

    return step


# ----------------------------------------------------------------------------- the RFT job


def policy_params(params: dict) -> dict:
    """The policy's params of an RFT state (the target critic dropped)."""
    return {k: v for k, v in params.items() if k != TARGET_Q}
