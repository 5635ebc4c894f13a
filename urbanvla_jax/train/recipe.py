"""A run's recipe, read from its config: the model, the tokenizer and chat format, the policy's
``InputSpec`` and record, the batch split and the grain pipeline that feeds it (what SFT, RFT,
export and the final evaluation all build from a config the same way)."""
from __future__ import annotations

import dataclasses
import logging

from urbanvla_jax.data import pipeline
from urbanvla_jax.models import presets
from urbanvla_jax.models.urbanvla import UrbanVLAConfig
from urbanvla_jax.policy.checkpoint import PolicyRecord
from urbanvla_jax.policy.transforms import ROADBOOK_HORIZON_M, ROADBOOK_STEP_M, InputSpec
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.sim import render as render_lib
from urbanvla_jax.sim import scene as scene_lib
from urbanvla_jax.sim import walkway as walkway_lib
from urbanvla_jax.text import chat
from urbanvla_jax.text.tokenizer import IM_END_TOKEN, IM_START_TOKEN, Tokenizer
from urbanvla_jax.train import pretrained

log = logging.getLogger(__name__)


def init_paths(config) -> dict[str, str]:
    """The ``init`` section of a run config (``train.pretrained``): key -> directory, "" = unused."""
    init = config.get("init")                      # absent in older runs' configs
    return {k: str(v) for k, v in (init.to_dict() if init is not None else {}).items()}


def text_setup(config) -> tuple[Tokenizer, str]:
    """(tokenizer, chat format name) of a run: the tokenizer follows the LLM (``init.llm``'s
    ``tokenizer.json``), else the run of ``init.urbanvla``, else the bundled one. ``model.chat_format``
    "" picks ChatML for an LLM whose tokenizer defines its tokens, the run's format for
    ``init.urbanvla``, and no format for the bundled tokenizer."""
    init = init_paths(config)
    if init.get("llm"):
        tokenizer = pretrained.llm_tokenizer(init["llm"])
        chatml = tokenizer.defines(IM_START_TOKEN) and tokenizer.defines(IM_END_TOKEN)
        default = "chatml" if chatml else None
    elif init.get("urbanvla"):
        record = pretrained.run_record(init["urbanvla"])
        tokenizer, default = record.tokenizer(), record.inputs.chat_format
    else:
        tokenizer, default = Tokenizer.default(), "none"
    name = config.model.get("chat_format", "")       # absent in older runs' configs
    if not name:
        if default is None:
            raise ValueError(f"model.chat_format: the tokenizer of init.llm ({init['llm']}) has no {IM_START_TOKEN} / "
                             f"{IM_END_TOKEN} tokens, so its chat format is not known; "
                             f"set one of {sorted(chat.CHAT_FORMATS)}")
        name = default
    return tokenizer, chat.get(name).name


def model_config(config, text: tuple[Tokenizer, str] | None = None) -> UrbanVLAConfig:
    """The model of a run ``config``: ``presets.from_config`` of its ``model`` section, with the
    chat format's prefix (``text_setup``, or ``text`` when given) as its text prefix, with
    ``model.oracle_perception`` the scene token and with ``loss.walkway_aux`` > 0 the auxiliary
    walkway head."""
    model = presets.from_config(config.model)
    if config.model.get("oracle_perception", False):     # absent in older runs' configs
        model = dataclasses.replace(model, scene_features=scene_lib.NUM_FEATURES)
    if walkway_weight(config):
        model = dataclasses.replace(model, walkway_fields=walkway_lib.NUM_GEOMETRY)
    tokenizer, chat_format = text or text_setup(config)
    prefix = chat.get(chat_format).prefix
    return dataclasses.replace(model, text_prefix=tuple(tokenizer.encode(prefix)) if prefix else ())


def walkway_weight(config) -> float:
    """The weight of the auxiliary walkway head's MSE in the SFT loss (0: no head)."""
    return float(config.loss.get("walkway_aux", 0.0))     # absent in older runs' configs


def tokens_per_sample(model: UrbanVLAConfig, max_tokens: int) -> int:
    """Decoder sequence length of a navigation sample with all frames and cameras.

    The text prefix, then history frames give ``1 + coarse_grid²`` tokens per camera, the newest
    frame ``1 + fine_grid²`` (one indicator token each), then the instruction and the action token.
    """
    v = model.vision
    visual = model.num_cameras * ((model.max_frames - 1) * (1 + v.coarse_grid**2) + 1 + v.fine_grid**2)
    return len(model.text_prefix) + visual + max_tokens + 1


def split_batch(config, shards: int = 1, processes: int = 1) -> tuple[int, int]:
    """(navigation, VideoQA) samples per step of ``batch_size`` split over ``shards`` data-parallel
    devices (the mesh's ``data`` x ``fsdp``) and ``processes`` JAX processes.

    The rule: each device gets ``rows = batch_size / shards`` samples, of which
    ``min(round(loss.videoqa_ratio * rows), rows - 1)`` are VideoQA (Python's ``round``: halves to
    even) and the rest navigation; the global shares are these times ``shards``, so both divide by
    the data-parallel size and any ``batch_size`` divisible by it works. On one device the VideoQA
    share is ``round(videoqa_ratio * batch_size)``. On more, wherever that one-device share is
    already ``k * shards`` (with navigation left over), this is the same split: then
    ``|videoqa_ratio * rows - k| <= 1 / (2 * shards) < 1/2``, so ``round(videoqa_ratio * rows) = k``.
    A device holding one sample holds navigation only; a ratio that rounds to no VideoQA sample per
    device gives none.

    Raises:
      ValueError: ``batch_size`` not divisible by ``shards``, or a share not divisible by
        ``processes`` (each process reads its part of both), naming ``batch_size``,
        ``loss.videoqa_ratio``, the data-parallel size and the process count.
    """
    ratio, batch = config.loss.videoqa_ratio, config.batch_size
    if not 0.0 <= ratio < 1.0:
        raise ValueError(f"loss.videoqa_ratio: expected in [0, 1), got {ratio}")
    where = (f"batch_size {batch} with loss.videoqa_ratio {ratio} over {shards} data-parallel devices "
             f"(mesh data x fsdp) in {processes} JAX process{'es' if processes > 1 else ''}")
    if batch % shards:
        lower = batch // shards * shards
        nearest = " or ".join(str(b) for b in (lower, lower + shards) if b > 0)
        raise ValueError(f"{where}: expected a batch_size divisible by the data-parallel size {shards} "
                         f"(e.g. {nearest})")
    rows = batch // shards
    videoqa = shards * min(int(round(ratio * rows)), rows - 1)
    navigation = batch - videoqa
    if navigation % processes or videoqa % processes:
        raise ValueError(f"{where}: its {navigation} navigation + {videoqa} VideoQA samples per step do not "
                         f"divide among the {processes} processes; expected a mesh whose data x fsdp size is a "
                         "multiple of the process count")
    return navigation, videoqa


def check_batch_split(config, shards: int, processes: int) -> None:
    """``split_batch`` of a run on ``shards`` data-parallel devices in ``processes`` JAX processes,
    before anything is collected or compiled; a warning when ``loss.videoqa_ratio`` > 0 gives no
    VideoQA samples at this size (the run then trains on navigation only)."""
    navigation, videoqa = split_batch(config, shards, processes)
    if config.loss.videoqa_ratio > 0 and videoqa == 0:
        log.warning("batch_size %d over %d data-parallel devices is %d sample(s) per device: "
                    "loss.videoqa_ratio %s rounds to no VideoQA samples, the run trains on navigation only "
                    "(a larger batch_size keeps VideoQA)", config.batch_size, shards, navigation // shards,
                    config.loss.videoqa_ratio)


def input_spec(config, model: UrbanVLAConfig, chat_format: str = "none") -> InputSpec:
    """How the run's policy builds its inputs: the model's frames, cameras, image size and
    waypoints, ``data.frame_stride``, ``data.instruction`` and ``data.max_tokens``, the paper's
    roadbook geometry, and the simulator's camera rig and decision rate (where its data and
    evaluation come from); a model with the scene token (oracle perception) reads the scene
    features and grey cameras."""
    return InputSpec(
        num_frames=model.max_frames, frame_stride=config.data.frame_stride,
        decision_dt_s=1.0 / env_lib.EnvConfig().decision_hz, image_size=tuple(model.image_size),
        azimuths=render_lib.CameraConfig().azimuths, num_cameras=model.num_cameras,
        max_tokens=config.data.max_tokens, roadbook_horizon_m=ROADBOOK_HORIZON_M, roadbook_step_m=ROADBOOK_STEP_M,
        roadbook_token=bool(model.roadbook_waypoints), num_waypoints=model.num_waypoints,
        trajectory_scale=tuple(model.trajectory_scale), chat_format=chat_format,
        instruction=config.data.get("instruction", "roadbook"),   # absent in older runs' configs
        scene_scale=tuple(scene_lib.SCALE.tolist()) if model.scene_features else (),
        grey_cameras=bool(model.scene_features),
    )


def policy_record(config, model: UrbanVLAConfig, text: tuple[Tokenizer, str] | None = None) -> PolicyRecord:
    """The policy a run of ``config`` saves with its checkpoints (model, inputs, tokenizer);
    ``text``: its ``text_setup`` when already known."""
    tokenizer, chat_format = text or text_setup(config)
    return PolicyRecord.create(model, input_spec(config, model, chat_format), tokenizer)


def run_record(config) -> PolicyRecord:
    """The policy record of a run ``config`` (``record.model`` is its model), from one ``text_setup``."""
    text = text_setup(config)
    return policy_record(config, model_config(config, text), text)


def pipeline_config(config, spec: InputSpec, navigation_datasets, videoqa_datasets=(), *,
                    tokenizer_json: str = "", shards: int = 1) -> pipeline.PipelineConfig:
    """The grain ``PipelineConfig`` of an SFT run on the given dataset directories, its samples
    built as the policy's inputs (``spec``) with the run's tokenizer (``tokenizer.json`` text,
    "" = the bundled one); the batch is split over ``shards`` data-parallel devices (``split_batch``)."""
    navigation, videoqa = split_batch(config, shards)
    if not videoqa_datasets:
        navigation, videoqa = config.batch_size, 0
    d = config.data
    return pipeline.PipelineConfig(
        inputs=spec,
        datasets=tuple((str(path), 1.0) for path in navigation_datasets),
        videoqa_datasets=tuple((str(path), 1.0) for path in videoqa_datasets),
        mode="sft",
        batch_size=navigation,
        videoqa_batch_size=videoqa,
        videoqa_max_tokens=d.videoqa_max_tokens,
        walkway_targets=walkway_weight(config) > 0,
        htl_probability=d.htl_probability,
        roadbook_shift_m=d.get("roadbook_shift_m", 0.0),   # absent in older runs' configs
        tokenizer_json=tokenizer_json,
        seed=config.seed,
        shuffle=d.shuffle,
        read_threads=d.read_threads,
        prefetch_buffer=d.prefetch_buffer,
    )
