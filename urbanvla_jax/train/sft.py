"""Supervised fine-tuning (paper §III-C): loss = β · MSE(trajectory) + CE(VideoQA answers).

A batch is ``{"navigation": navigation batch, "videoqa": VideoQA batch}`` (keys in the
``data.pipeline`` module docstring); the VideoQA part may be absent (mixing ratio 0). The
navigation loss is the MSE of normalised trajectories; VideoQA is next-token cross-entropy on the answer tokens
only (``loss_mask``), the prompt being context.
"""
from __future__ import annotations

import logging
import re
from collections.abc import Callable, Sequence
from typing import Any

import grain
import jax
import jax.numpy as jnp
import optax

from urbanvla_jax.data import pipeline
from urbanvla_jax.evaluation import grid
from urbanvla_jax.keys import INPUT_KEYS
from urbanvla_jax.models import heads, presets
from urbanvla_jax.models.urbanvla import UrbanVLA, UrbanVLAConfig, init_params, navigation_keys
from urbanvla_jax.parallel import distributed
from urbanvla_jax.policy.checkpoint import PolicyRecord, abstract_params
from urbanvla_jax.train import datasets, flops, loop, open_loop, optim, perception, pretrained, recipe
from urbanvla_jax.train.state import TrainState

log = logging.getLogger(__name__)


def model_inputs(batch: dict, keys=INPUT_KEYS) -> dict:
    """The model's keyword inputs of a batch: ``INPUT_KEYS`` (VideoQA) or ``navigation_keys``."""
    return {k: batch[k] for k in keys}


def answer_cross_entropy(logits: jax.Array, tokens: jax.Array, loss_mask: jax.Array) -> jax.Array:
    """Mean next-token cross-entropy over answer tokens.

    Args:
      logits: (B, L, V) float32; ``logits[:, l]`` predicts ``tokens[:, l + 1]``.
      tokens: (B, L) int32 prompt + answer ids.
      loss_mask: (B, L) bool, True on answer tokens (each is a prediction target).
    Returns:
      () float32 mean negative log-likelihood (nats) over masked targets; 0 if none.
    """
    nll = optax.softmax_cross_entropy_with_integer_labels(
        logits[:, :-1].astype(jnp.float32), tokens[:, 1:]
    )
    mask = loss_mask[:, 1:].astype(jnp.float32)
    return jnp.sum(nll * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def waypoint_errors(
    prediction: jax.Array, target: jax.Array, scale: Sequence[float]
) -> tuple[jax.Array, jax.Array]:
    """Average and final waypoint L2 errors in metres (x, y only), as CityWalker reports them.

    Args:
      prediction, target: (B, N, 3) normalised trajectories.
      scale: (3,) trajectory scales (x m, y m, yaw rad).
    Returns:
      (average over waypoints and batch, final waypoint averaged over batch), metres.
    """
    per_sample = open_loop.errors(prediction, target, scale)
    return jnp.mean(per_sample["ade_m"]), jnp.mean(per_sample["fde_m"])


def walkway_mse(prediction: jax.Array, target: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean squared error (B, F) of the auxiliary walkway head over the samples of ``mask`` (B,)
    bool (those whose step has scene features); 0 when none has."""
    weights = mask.astype(jnp.float32)[:, None]
    return jnp.sum(weights * (prediction - target) ** 2) / jnp.maximum(jnp.sum(weights) * target.shape[-1], 1.0)


def sft_loss(
    params, model: UrbanVLA, batch: dict, *, beta: float, walkway_weight: float = 0.0
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """β · trajectory MSE + VideoQA CE (+ ``walkway_weight`` · the auxiliary walkway head's MSE,
    when the model has the head), and per-term metrics.

    Returns ``(loss, metrics)`` with ``trajectory_mse``, ``videoqa_ce`` (0 without VideoQA),
    ``ade_m`` / ``fde_m`` (average / final waypoint error, metres) and, with the head,
    ``walkway_mse``.
    """
    variables = {"params": params}
    nav = batch["navigation"]
    output = model.apply(variables, **model_inputs(nav, navigation_keys(model.config)), method=UrbanVLA.navigate)
    prediction = output.trajectory
    mse = heads.trajectory_mse(prediction, nav["trajectory"])
    ade, fde = waypoint_errors(prediction, nav["trajectory"], model.config.trajectory_scale)
    ce = jnp.zeros((), jnp.float32)
    if "videoqa" in batch:
        qa = batch["videoqa"]
        logits = model.apply(variables, **model_inputs(qa), method=UrbanVLA.videoqa)
        ce = answer_cross_entropy(logits, qa["tokens"], qa["loss_mask"])
    loss = beta * mse + ce
    metrics = {"trajectory_mse": mse, "videoqa_ce": ce, "ade_m": ade, "fde_m": fde}
    if output.walkway is not None:
        metrics["walkway_mse"] = walkway_mse(output.walkway, nav["walkway"], nav["walkway_mask"])
        loss = loss + walkway_weight * metrics["walkway_mse"]
    return loss, metrics


def make_sft_step(
    model: UrbanVLA,
    tx: optax.GradientTransformation,
    *,
    beta: float,
    walkway_weight: float = 0.0,
    schedule: Callable[[jax.Array], jax.Array] | None = None,
    freeze: Sequence[str] = (),
) -> Callable[[TrainState, dict], tuple[TrainState, dict]]:
    """The pure SFT step ``step(state, batch) -> (state, metrics)`` (jit it with shardings).

    ``freeze``: the regexes of the params ``tx`` freezes; the loss is differentiated with them
    held constant (``optim.frozen_as_constants``), so frozen modules cost no backward pass.

    Metrics: ``loss``, the terms of ``sft_loss``, ``grad_norm``, ``update_norm``,
    ``param_norm``, ``skipped`` (total non-finite steps so far) and ``learning_rate``.
    """

    def step(state: TrainState, batch: dict) -> tuple[TrainState, dict]:
        state, _ = state.next_rng()
        loss_of = lambda params: sft_loss(optim.frozen_as_constants(params, freeze), model, batch,  # noqa: E731
                                          beta=beta, walkway_weight=walkway_weight)
        (loss, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
        learning_rate = schedule(state.step - state.skipped) if schedule is not None else jnp.zeros(())
        state, opt_metrics = optim.apply_gradients(state, grads, loss, tx)
        return state, {"loss": loss, **metrics, **opt_metrics, "learning_rate": learning_rate}

    return step


# ----------------------------------------------------------------------------- the SFT job


def as_sft_batches(dataset: grain.IterDataset) -> grain.IterDataset:
    """Pipeline batches -> ``{"navigation": ..., ["videoqa": ...]}`` (a bare batch is navigation)."""
    return dataset.map(lambda b: b if "navigation" in b else {"navigation": b})


def make_task(config, make_data: Callable[[], Any] | None = None, *, progress: bool = True) -> loop.Task:
    """The SFT job of ``config`` for ``loop.train``.

    ``make_data`` replaces the default data (simulator datasets collected or reused from
    ``config.data.cache_dir``, each batch split into navigation and VideoQA samples by
    ``recipe.split_batch`` over the data-parallel devices of ``config.mesh`` on all devices) with any
    iterator factory of SFT batches. ``progress``: progress bars while collecting datasets or
    training the perception stage of ``init.vision``.
    """
    record = recipe.run_record(config)
    model_cfg = record.model
    model = UrbanVLA(model_cfg)
    tokens = recipe.tokens_per_sample(model_cfg, config.data.max_tokens)
    paths, prepare = vision_stage(config, model_cfg, progress=progress)
    if prepare is not None:            # the plan is made once the stage it reads is trained
        start = deferred_warm_start(config, model_cfg, paths)
        report = (f"init.vision = {recipe.init_paths(config)['vision']}: the perception stage in {paths['vision']} is "
                  "trained before SFT (it is not in the cache yet)")
        replaced = tuple(p for p in pretrained.describe_paths(abstract_params(model_cfg))
                         if p.startswith(pretrained.VISION))
    else:
        init = init_plan(config, model_cfg, paths)
        start = None if init is None else warm_start(init)
        report = None if init is None else init.report()
        replaced = () if init is None else tuple(init.assignment)
    schedule = optim.learning_rate(config.optimizer, config.steps)
    tx = optim.make_optimizer(config.optimizer, config.steps)
    if make_data is None:
        def make_data():
            navigation, videoqa = distributed.primary_first(
                lambda: datasets.ensure_sft_datasets(config, model_cfg, progress=progress))
            pipe = recipe.pipeline_config(config, record.inputs, navigation, videoqa,
                                          tokenizer_json=record.tokenizer_json,
                                          shards=loop.data_parallel_size(config, jax.device_count()))
            return iter(as_sft_batches(pipeline.make_pipeline(pipe)))

    return loop.Task(
        init_params=lambda rng: init_params(model, rng),
        tx=tx,
        step=make_sft_step(model, tx, beta=config.loss.beta, walkway_weight=recipe.walkway_weight(config),
                           schedule=schedule, freeze=tuple(config.optimizer.freeze)),
        make_data=make_data,
        freeze=tuple(config.optimizer.freeze),
        tokens_per_sample=tokens,
        flops_per_sample=flops.train_flops_per_sample(model_cfg, tokens, vision_frozen=vision_frozen(config)),
        activation_bytes=lambda batch: flops.decoder_activation_bytes(model_cfg.llm, tokens, batch),
        warm_start=start,
        init_report=report,
        init_paths=replaced,
        prepare=prepare,
        policy=record.to_json(),
        curves=CURVES,
        make_validation=open_loop_validation(config, record),
        validate_every=int(config.eval.open_loop.every) if "open_loop" in config.eval else 0,
        check_batch=lambda shards, processes: recipe.check_batch_split(config, shards, processes),
    )


# The losses and errors of curves.png, with the open-loop check's lateral errors in one panel.
CURVES = (*loop.CURVES, tuple(f"open_loop_{p}lateral_m" for p in open_loop.PREFIXES))


def open_loop_validation(config, record: PolicyRecord):
    """The loop's ``make_validation`` of ``config.eval.open_loop`` (``train.open_loop``): its
    development datasets are collected (or reused from ``data.cache_dir``) when training starts."""
    check = config.eval.get("open_loop")                 # absent in older runs' configs
    if check is None or not check.every:
        return None

    def pipes():
        roots = distributed.primary_first(lambda: open_loop.heldout_datasets(
            check.tasks, ("test",), check.behaviours, episodes=int(check.episodes), collect_seed=0,
            image_size=int(record.model.image_size[0]), num_waypoints=record.model.num_waypoints,
            cache_dir=config.data.cache_dir, max_steps=int(config.data.max_steps)))
        return {cell: recipe.pipeline_config(config, record.inputs, [root], tokenizer_json=record.tokenizer_json)
                for cell, root in roots.items()}

    return open_loop.make_validation(record.model, pipes, int(check.max_samples))


def vision_frozen(config) -> bool:
    """Whether ``optimizer.freeze`` freezes the vision encoders (the dry run's FLOP count)."""
    probe = "visual/encoder/dinov2/embeddings/projection/kernel"
    return any(re.search(pattern, probe) for pattern in config.optimizer.freeze)


def init_plan(config, model: UrbanVLAConfig, paths: dict[str, str] | None = None) -> pretrained.InitPlan | None:
    """The ``train.pretrained`` plan of the run's ``init`` keys (``paths``: them resolved by
    ``vision_stage``; None when all are empty): configs, headers and metadata are read and checked
    against the model's param shapes now, before any compute."""
    init = recipe.init_paths(config) if paths is None else paths
    if not any(init.values()):
        return None
    return pretrained.plan(model, init, pretrained.describe_paths(abstract_params(model)))


def vision_stage(config, model: UrbanVLAConfig, *,
                 progress: bool = True) -> tuple[dict[str, str], Callable[[], Any] | None]:
    """(the ``init`` paths with ``init.vision`` resolved, the stage to train first or None).

    An ``init.vision`` that names a perception config (``perception.py:small``) becomes its cached
    run (``train.perception.stage_dir``), checked now to hold this model's encoders; while that run
    is unfinished, the returned callable trains (or resumes) it, with progress bars if ``progress``."""
    paths = recipe.init_paths(config)
    spec = paths.get("vision", "")
    if not spec or not perception.is_config_spec(spec):
        return paths, None
    stage, stage_config = perception.stage_dir(spec, config.data.cache_dir)
    perception.check_fits(stage_config, model)
    paths = {**paths, "vision": str(stage)}
    if perception.is_finished(stage, stage_config):
        return paths, None
    return paths, lambda: perception.ensure_stage(spec, config.data.cache_dir, progress=progress)


def deferred_warm_start(config, model: UrbanVLAConfig, paths: dict[str, str]):
    """``warm_start`` of a plan made when the run starts, after its perception stage is trained."""
    def start(params, mesh):
        return warm_start(init_plan(config, model, paths))(params, mesh)

    return start


def warm_start(init: pretrained.InitPlan):
    """``(params, mesh) -> params`` of a new run: ``init`` applied, its report logged."""
    def start(params, mesh):
        del mesh                       # the loaded arrays take the shardings of ``params``
        log.warning("initialising from pretrained checkpoints:\n%s", init.report())
        return init.apply(params)

    return start


def make_evaluation(config, *, progress: bool = True) -> Callable[[Any], dict]:
    """The run's final closed-loop evaluation, ``workdir -> results`` (``evaluation.grid``), with
    progress bars if ``progress``."""
    size = presets.from_config(config.model).image_size[0]      # no tokenizer needed for it
    return grid.make_evaluation(config.eval, task=config.task, image_size=size, progress=progress)
