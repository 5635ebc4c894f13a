"""The perception stage: a preset's vision encoders trained on the simulator's privileged labels.

``config.task = "perception"`` (``configs/perception.py``). The loss is a weighted sum of

* the soft cross-entropy of each patch's class logits against its pixels' class fractions,
* the L1 error of each patch's log depth (log metres),
* the MSE of the frame's walkway geometry, each field divided by ``GEOMETRY_SCALE``,

on frames of train-split scenes rendered on the fly (``data.perception``). The finished run's
evaluation is the linear probe of its encoders (``train.probe``) on held-out test-split frames.

SFT starts from such a run with ``init.vision`` (``train.pretrained``): either a run directory or
a config spec such as ``perception.py:small``, the run of that config being trained first, or
reused, under ``<data.cache_dir>/../perception/<name>-<digest>`` (``stage_dir``): another config
is another digest, never a silent reuse.
"""
from __future__ import annotations

import hashlib
import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax

from urbanvla_jax.data import perception as frames_lib
from urbanvla_jax.models import presets
from urbanvla_jax.models.perception import PerceptionModel, init_params
from urbanvla_jax.models.urbanvla import UrbanVLAConfig
from urbanvla_jax.runs.checkpointer import Checkpointer
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import walkway as walkway_lib
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import flops, loop, optim, probe
from urbanvla_jax.train.state import TrainState

log = logging.getLogger(__name__)

# Divisors of the walkway geometry targets (GEOMETRY_FIELDS): m, rad, m, rad, m, side.
GEOMETRY_SCALE = (2.0, 0.5, 2.0, 0.5, 10.0, 1.0)
# The params of a perception run that are UrbanVLA's ``visual/encoder``.
ENCODER = "encoder"


def model_config(config) -> UrbanVLAConfig:
    """The preset whose encoders a perception ``config`` trains (``presets.from_config``)."""
    return presets.from_config(config.model)


def make_model(config) -> PerceptionModel:
    model = model_config(config)
    return PerceptionModel(model.vision, model.num_cameras, render_lib.NUM_PIXEL_CLASSES,
                           walkway_lib.NUM_GEOMETRY)


def frame_config(config, *, split: str = "train", scenes: int | None = None, scene_seed: int | None = None,
                 seed: int | None = None) -> frames_lib.FrameConfig:
    """The ``FrameConfig`` of a perception ``config`` (its train stream unless overridden)."""
    d, model = config.data, model_config(config)
    if model.image_size[0] != model.image_size[1]:
        raise ValueError(f"model.preset: the simulator renders square cameras, got {model.image_size}")
    return frames_lib.FrameConfig(
        split=split, scenes=int(d.scenes if scenes is None else scenes),
        scene_seed=int(d.scene_seed if scene_seed is None else scene_seed),
        socialnav_every=int(d.socialnav_every), frames_per_group=int(d.frames_per_group),
        image_size=int(model.image_size[0]), lateral_m=float(d.lateral_m), heading_rad=float(d.heading_rad),
        corner_fraction=float(d.corner_fraction), corner_window_m=float(d.corner_window_m),
        seed=int(config.seed if seed is None else seed))


def frame_source(config, **overrides) -> frames_lib.FrameSource:
    return frames_lib.FrameSource(frame_config(config, **overrides), model_config(config).vision.patch_grid)


def perception_loss(params, model: PerceptionModel, batch: dict, weights: dict[str, float]):
    """(loss, metrics) of a frame batch: the weighted head losses and per-head diagnostics."""
    out = model.apply({"params": params}, batch["images"])
    log_p = jax.nn.log_softmax(out["semantic_logits"], axis=-1)
    semantic = -jnp.mean(jnp.sum(batch["semantic"] * log_p, axis=-1))
    depth = jnp.mean(jnp.abs(out["log_depth"] - batch["log_depth"]))
    scale = jnp.asarray(GEOMETRY_SCALE, jnp.float32)
    geometry = jnp.mean((out["geometry"] - batch["geometry"] / scale) ** 2)
    loss = weights["semantic"] * semantic + weights["depth"] * depth + weights["geometry"] * geometry
    error = jnp.abs(out["geometry"] * scale - batch["geometry"])
    accuracy = jnp.mean(jnp.argmax(out["semantic_logits"], -1) == jnp.argmax(batch["semantic"], -1))
    return loss, {"semantic_ce": semantic, "depth_l1": depth, "geometry_mse": geometry,
                  "semantic_accuracy": accuracy, "lateral_mae_m": jnp.mean(error[:, 0]),
                  "heading_mae_rad": jnp.mean(error[:, 1])}


def make_step(model: PerceptionModel, tx: optax.GradientTransformation, weights: dict[str, float],
              schedule: Callable[[jax.Array], jax.Array], freeze=()):
    """The pure step ``(TrainState, batch) -> (TrainState, metrics)``."""

    def step(state: TrainState, batch: dict):
        state, _ = state.next_rng()
        loss_of = lambda params: perception_loss(optim.frozen_as_constants(params, freeze), model, batch, weights)  # noqa: E731
        (loss, metrics), grads = jax.value_and_grad(loss_of, has_aux=True)(state.params)
        learning_rate = schedule(state.step - state.skipped)
        state, opt_metrics = optim.apply_gradients(state, grads, loss, tx)
        return state, {"loss": loss, **metrics, **opt_metrics, "learning_rate": learning_rate}

    return step


CURVES = ("loss", "semantic_ce", "depth_l1", "geometry_mse", "lateral_mae_m", "heading_mae_rad")
EVAL_COUNTS = ("train_groups", "heldout_groups", "heldout_scenes")


def _check_eval(config) -> None:
    for key in EVAL_COUNTS:
        value = config.eval[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"config.eval.{key}: expected an integer >= 1, got {value!r}")


def _weights(config) -> dict[str, float]:
    weights = {k: float(config.loss[k]) for k in ("semantic", "depth", "geometry")}
    bad = {k: v for k, v in weights.items() if not (np.isfinite(v) and v >= 0)}
    if bad or not any(weights.values()):
        raise ValueError(f"config.loss: expected finite weights >= 0, not all 0, got {weights}")
    return weights


def make_task(config, make_data: Callable[[], Any] | None = None, *, progress: bool = True) -> loop.Task:
    """The perception job of ``config`` for ``loop.train``. ``progress``: the keyword of every task's
    ``make_task`` (``loop.TASK_MODULES``); frames are rendered as they are read, with no progress bar."""
    del progress
    model = make_model(config)
    weights = _weights(config)
    _check_eval(config)
    image_size = tuple(model_config(config).image_size)
    tx = optim.make_optimizer(config.optimizer, config.steps)
    schedule = optim.learning_rate(config.optimizer, config.steps)
    source = frame_source(config)            # validates the frame settings before anything runs
    if config.batch_size % config.data.frames_per_group:
        raise ValueError(f"config.batch_size: expected a multiple of data.frames_per_group "
                         f"({config.data.frames_per_group}), got {config.batch_size}")
    if make_data is None:
        make_data = lambda: iter(frames_lib.make_stream(  # noqa: E731
            source, config.batch_size, read_threads=config.data.read_threads,
            prefetch_buffer=config.data.prefetch_buffer))
    v = model.vision
    per_frame = model.num_cameras * (flops.vit_forward_flops(v.dinov2, v.dinov2_image_size)
                          + flops.vit_forward_flops(v.siglip, v.siglip_image_size))
    return loop.Task(
        init_params=lambda rng: init_params(model, rng, image_size),
        tx=tx,
        step=make_step(model, tx, weights, schedule, tuple(config.optimizer.freeze)),
        make_data=make_data,
        freeze=tuple(config.optimizer.freeze),
        flops_per_sample=3 * per_frame,
        curves=CURVES,
    )


def _run_config(checkpointer: Checkpointer, field: str) -> tuple[Any, int]:
    stored, step = checkpointer.latest_json("config")
    config = config_lib.from_json(json.dumps(stored))
    if config.get("task") != "perception":
        raise ValueError(f"{field}: {checkpointer.workdir} is a {config.get('task')!r} run, not a perception run")
    return config, step


def read_run(workdir: str | Path, field: str = "init.vision") -> tuple[Any, int]:
    """(config, newest step) of a perception run; ``ValueError`` naming ``field`` if it is none."""
    checkpointer = Checkpointer(workdir, read_only=True, async_save=False, field=field)
    try:
        return _run_config(checkpointer, field)
    finally:
        checkpointer.close()


def abstract_state(config, sharding=None):
    """The abstract TrainState of a perception run (leaves on ``sharding``, default the first device)."""
    sharding = sharding or jax.sharding.SingleDeviceSharding(jax.devices()[0])
    abstract, _ = loop.abstract_train_state(make_task(config, make_data=lambda: None), jax.random.key(0))
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding), abstract)


def restore_params(workdir: str | Path, field: str = "init.vision", step: int | None = None) -> tuple[dict, Any, int]:
    """(params, the run's config, step) of checkpoint ``step`` (default the newest) of a perception run."""
    checkpointer = Checkpointer(workdir, read_only=True, async_save=False, field=field)
    try:
        config, newest = _run_config(checkpointer, field)
        step = newest if step is None else step
        state = checkpointer.restore_item(step, "state", abstract_state(config))
    finally:
        checkpointer.close()
    return state.params, config, step


def make_evaluation(config, *, progress: bool = True) -> Callable[[Path], dict]:
    """``workdir -> probe scores`` of the finished run's encoders on held-out frames. ``progress``: the
    keyword of every task's ``make_evaluation`` (``loop.TASK_MODULES``); the probe draws no progress bar."""
    del progress
    e = config.eval

    def run(workdir) -> dict:
        params, _, _ = restore_params(workdir, field="workdir")
        fit = frame_source(config, seed=config.seed + 1).frames(int(e.train_groups))
        heldout = frame_source(config, split="test", scenes=int(e.heldout_scenes), scene_seed=int(e.heldout_seed),
                               seed=int(e.heldout_seed)).frames(int(e.heldout_groups))
        scores = probe.probe_encoder(make_model(config).vision, params[ENCODER], fit, heldout)
        print(format_scores("perception", scores), flush=True)
        return scores

    return run


def format_scores(name: str, scores: dict[str, float]) -> str:
    """One line of the probe's headline numbers."""
    return (f"{name:<28} semantic acc {scores['semantic_accuracy']:.3f}  walkable IoU {scores['walkable_iou']:.3f}  "
            f"depth AbsRel {scores['depth_absrel']:.3f}  lateral MAE {scores['lateral_m_mae']:.3f} m  "
            f"heading MAE {scores['heading_rad_mae']:.3f} rad")


# ----------------------------------------------------------------------------- SFT's init.vision


def is_config_spec(value: str) -> bool:
    """Whether ``init.vision`` names a config (``perception.py[:size]``) rather than a run directory."""
    return value.partition(":")[0].endswith(".py")


def stage_dir(spec: str, cache_dir: str) -> tuple[Path, Any]:
    """(run directory, config) of the perception stage of config ``spec`` in the cache: a digest
    of the resolved config names it, so that another config never reuses this one's run."""
    config = config_lib.load_config(spec)
    if config.get("task") != "perception":
        raise ValueError(f"init.vision: {spec} is a {config.get('task')!r} config, not a perception one")
    text = config_lib.to_json(config)
    digest = hashlib.sha256(text.encode()).hexdigest()[:12]
    root = Path(cache_dir).expanduser().resolve().parent / "perception"
    return root / f"{config.name}-{digest}", config


def is_finished(workdir: Path, config) -> bool:
    """Whether the perception run in ``workdir`` has its last checkpoint (``config.steps``)."""
    steps = loop.finished_steps(workdir)
    return bool(steps) and steps[-1] >= config.steps


def ensure_stage(spec: str, cache_dir: str, *, progress: bool = True) -> Path:
    """The cached perception run of ``spec``, trained (or its training resumed) when unfinished."""
    workdir, config = stage_dir(spec, cache_dir)
    if is_finished(workdir, config):
        return workdir
    log.warning("perception stage %s: training into %s", spec, workdir)
    loop.train(config, workdir, make_task(config), evaluate=make_evaluation(config), progress=progress,
               disconnect=False)
    return workdir


def check_fits(perception_config, model: UrbanVLAConfig, field: str = "init.vision") -> None:
    """``ValueError`` unless a perception run's encoders are those of ``model`` (same VisionConfig)."""
    theirs = model_config(perception_config).vision
    ours = model.vision
    for name in ("dinov2", "siglip", "dinov2_image_size", "siglip_image_size", "feature_layer"):
        if getattr(theirs, name) != getattr(ours, name):
            raise ValueError(f"{field}: the perception run's vision.{name} is {getattr(theirs, name)!r}, the "
                             f"SFT model's is {getattr(ours, name)!r} (preset {perception_config.model.preset!r} "
                             f"is not this run's)")

