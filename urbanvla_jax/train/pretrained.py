"""A new run's params from pretrained checkpoints: the ``init`` section of a training config.

    init.llm       Qwen2ForCausalLM             -> llm/...
    init.dinov2    Dinov2Model                  -> visual/encoder/dinov2/...
    init.siglip    SiglipVisionModel / SiglipModel's vision tower -> visual/encoder/siglip/...
    init.urbanvla  a whole UrbanVLA: another training run's directory -> every param it has
    init.vision    a perception run (``train.perception``)  -> visual/encoder/...

Each of the first three names a downloaded Hugging Face directory (``config.json`` +
``*.safetensors``) or its ``third_party_weights/convert.py`` output. ``init.urbanvla`` is applied
first, then ``init.vision``, then the parts, so a narrower key overrides a wider one there.
Everything no key provides (projector, indicator tokens, action query and head, value heads,
roadbook token) keeps its fresh initialisation.

``plan(model, init)`` reads only configs, headers and checkpoint metadata: it maps every tensor to
its param path and fails, before any compute, on the first tensor whose shape does not fit the
preset (naming the tensor, the param and both shapes), on a missing or unexpected tensor, and on a
config value that changes the numerics (norm epsilons, RoPE base). ``InitPlan.apply`` then reads
the tensors leaf by leaf straight onto each param's sharding: host memory holds one leaf at a time
beside the device arrays, never a copy per device.
"""
from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np

from urbanvla_jax import pytree
from urbanvla_jax.models import converted, hf
from urbanvla_jax.models.qwen2 import Qwen2ForCausalLM
from urbanvla_jax.models.urbanvla import UrbanVLAConfig
from urbanvla_jax.models.vit import ViT
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.runs.checkpointer import Checkpointer
from urbanvla_jax.text.tokenizer import Tokenizer
from urbanvla_jax.train import perception

# Part key -> where its params go in UrbanVLA's tree.
PARTS = {"llm": "llm", "dinov2": "visual/encoder/dinov2", "siglip": "visual/encoder/siglip"}
VISION = "visual/encoder"
KEYS = ("urbanvla", "vision", *PARTS)    # application order: a narrower key overrides a wider one
TOKENIZER_FILE = "tokenizer.json"


@dataclasses.dataclass(frozen=True)
class Source:
    """One checkpoint of a plan.

    Attributes:
      key: the config key naming it (``init.llm``, ...).
      path: its directory.
      kind: what it is, for the report.
      leaves: our param path -> (shape, the checkpoint's tensor name(s)), in the checkpoint's order.
      dropped: the checkpoint's tensors the model has no place for by design (SigLIP's MAP head).
      load: ``{param path: jax.ShapeDtypeStruct with sharding}`` -> ``{param path: jax.Array}``.
    """

    key: str
    path: str
    kind: str
    leaves: dict[str, tuple[tuple[int, ...], str]]
    dropped: tuple[str, ...]
    load: Callable[[dict[str, jax.ShapeDtypeStruct]], dict[str, jax.Array]]


@dataclasses.dataclass(frozen=True)
class InitPlan:
    """Which param comes from which checkpoint (``assignment``: param path -> source key) for a
    model whose params have the shapes ``target`` (path -> shape)."""

    sources: tuple[Source, ...]
    assignment: dict[str, str]
    target: dict[str, tuple[int, ...]]

    def report(self) -> str:
        """Lines saying, per source, what it fills, and what stays fresh."""
        target, lines = self.target, []
        for source in self.sources:
            paths = [p for p, key in self.assignment.items() if key == source.key]
            count = sum(math.prod(target[p]) for p in paths)
            lines.append(f"{source.key} = {source.path} ({source.kind}): {len(paths)} params, "
                         f"{count:,} values -> {', '.join(_prefixes(paths))}")
            if source.dropped:
                lines.append(f"  not used (no place in the model): {', '.join(source.dropped)}")
        fresh = [p for p in target if p not in self.assignment]
        count = sum(math.prod(target[p]) for p in fresh)
        lines.append(f"freshly initialised: {len(fresh)} params, {count:,} values -> {', '.join(_prefixes(fresh))}")
        return "\n".join(lines)

    def apply(self, params):
        """``params`` (jax arrays, possibly sharded) with the planned ones read from their
        checkpoints onto the same shardings; the replaced arrays are deleted as it goes."""
        flat = pytree.flatten_dict(params)
        for source in self.sources:
            wanted = [p for p, key in self.assignment.items() if key == source.key]
            targets = {p: jax.ShapeDtypeStruct(flat[p].shape, flat[p].dtype, sharding=flat[p].sharding)
                       for p in wanted}
            for path, array in source.load(targets).items():
                flat[path].delete()
                flat[path] = array
        return pytree.unflatten_dict(flat)


def _prefixes(paths) -> list[str]:
    """Module names of param paths: two levels deep, three under ``visual``."""
    seen: dict[str, None] = {}
    for p in paths:
        parts = p.split("/")
        seen.setdefault("/".join(parts[:3 if parts[0] == "visual" else 2]), None)
    return list(seen) or ["nothing"]


# ----------------------------------------------------------------------------- sources


def _flat_leaves(tree, prefix: str) -> dict[str, Any]:
    return {f"{prefix}/{path}" if prefix else path: leaf
            for path, leaf in pytree.flatten_dict(tree).items()}


def _place(host: np.ndarray, target: jax.ShapeDtypeStruct) -> jax.Array:
    """``host`` as a global array on ``target.sharding``: each addressable device receives its own
    slice, copied out and sent one at a time."""
    devices = target.sharding.addressable_devices_indices_map(target.shape)
    shards = [jax.device_put(np.array(host[index], target.dtype), device) for device, index in devices.items()]
    return jax.make_array_from_single_device_arrays(target.shape, target.sharding, shards)


def _hf_loader(lazy: dict[str, hf.LazyTensor]):
    """Reads the HF tensors of each target param (its layers stacked) and places it, one at a time."""
    def load(targets):
        return {path: _place(lazy[path].read(), target) for path, target in targets.items()}

    return load


def _orbax_loader(abstract: dict[str, jax.ShapeDtypeStruct], restore: Callable[[Any], Any], theirs: dict[str, str]):
    """Reads an orbax params item (``abstract``: its leaves by its own paths; ``theirs``: our path ->
    its path) with each wanted leaf on its target's sharding; the others go to the first device
    and are dropped."""
    def load(targets):
        spare = jax.sharding.SingleDeviceSharding(jax.devices()[0])
        wanted = {theirs[p]: t for p, t in targets.items()}
        tree = {p: wanted[p] if p in wanted else jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=spare)
                for p, a in abstract.items()}
        restored = pytree.flatten_dict(restore(pytree.unflatten_dict(tree)))
        return {p: restored[theirs[p]] for p in targets}

    return load


def _part_module(key: str, part: str, module) -> None:
    want = {"llm": Qwen2ForCausalLM, "dinov2": ViT, "siglip": ViT}[part]
    variant = getattr(getattr(module, "config", None), "variant", part)
    if not isinstance(module, want) or (part != "llm" and variant != part):
        raise ValueError(f"{key}: expected a {part} checkpoint, got {type(module).__name__}"
                         f"{f' ({variant})' if part != 'llm' else ''}")


def _part_leaves(part: str, tree) -> tuple[dict[str, Any], tuple[str, ...]]:
    """(our path -> leaf, dropped names) of a part's checkpoint tree."""
    if part == "llm":
        tree = tree["model"]
    dropped = ()
    if part == "siglip" and "head" in tree:
        tree = {k: v for k, v in tree.items() if k != "head"}
        dropped = ("head (SigLIP's MAP pooling head)",)
    return _flat_leaves(tree, PARTS[part]), dropped


def _part_source(key: str, part: str, path: str) -> tuple[Source, Any]:
    """(source, the checkpoint's module config) of ``init.<part>``."""
    if converted.is_converted(path):
        module, abstract = converted.read(path)
        _part_module(key, part, module)
        leaves, dropped = _part_leaves(part, abstract)
        prefix = "model/" if part == "llm" else ""
        theirs = {ours: prefix + ours[len(PARTS[part]) + 1:] for ours in leaves}
        load = _orbax_loader(_flat_leaves(abstract, ""), lambda target: converted.restore(path, target), theirs)
        described = {p: (tuple(a.shape), f"params/{theirs[p]}") for p, a in leaves.items()}
        return (Source(f"init.{part}", path, f"converted {type(module).__name__}", described, dropped, load),
                module.config)
    module, lazy = hf.read_pretrained(path)
    _part_module(key, part, module)
    leaves, dropped = _part_leaves(part, lazy)
    described = {p: (leaf.shape, leaf.source) for p, leaf in leaves.items()}
    return Source(f"init.{part}", path, f"Hugging Face {type(module).__name__}", described, dropped,
                  _hf_loader(leaves)), module.config


def _run_source(path: str) -> tuple[Source, UrbanVLAConfig]:
    """(source, its model config) of ``init.urbanvla``: the newest policy params of a run."""
    record, step = policy_checkpoint.read_record(path, field="init.urbanvla")
    abstract = _flat_leaves(policy_checkpoint.abstract_params(record.model), "")

    def restore(target):
        checkpointer = Checkpointer(path, read_only=True, async_save=False, field="init.urbanvla")
        try:
            return checkpointer.restore_item(step, "params", target)
        finally:
            checkpointer.close()

    described = {p: (tuple(a.shape), f"params/{p}") for p, a in abstract.items()}
    return Source("init.urbanvla", path, f"UrbanVLA run, step {step}", described, (),
                  _orbax_loader(abstract, restore, {p: p for p in abstract})), record.model


def _vision_source(path: str, model: UrbanVLAConfig) -> Source:
    """The source of ``init.vision``: the encoders of the newest checkpoint of a perception run."""
    config, step = perception.read_run(path)
    perception.check_fits(config, model)
    abstract = perception.abstract_state(config)
    encoder = _flat_leaves(abstract.params[perception.ENCODER], VISION)

    def load(targets):
        params, _, _ = perception.restore_params(path, step=step)
        ours = _flat_leaves(params[perception.ENCODER], VISION)
        return {p: _place(np.asarray(ours[p]), target) for p, target in targets.items()}

    described = {p: (tuple(a.shape), f"state/params/{perception.ENCODER}/{p[len(VISION) + 1:]}")
                 for p, a in encoder.items()}
    return Source("init.vision", path, f"perception run, step {step}", described, (), load)


# ----------------------------------------------------------------------------- fit checks


def _check_numerics(key: str, got, want, fields: tuple[str, ...], where: str) -> None:
    for name in fields:
        a, b = getattr(got, name), getattr(want, name)
        if a != b:
            raise ValueError(f"{key}: the checkpoint's {name} is {a!r}, the preset's {where}.{name} is {b!r}")


def _check_part_config(key: str, part: str, got, model: UrbanVLAConfig) -> None:
    if part == "llm":
        _check_numerics(key, got, model.llm, ("rope_theta", "rms_norm_eps"), "llm")
    else:
        _check_numerics(key, got, getattr(model.vision, part), ("variant", "layer_norm_eps"), f"vision.{part}")


def _check_fits(source: Source, target: Mapping[str, tuple[int, ...]], prefix: str | None) -> None:
    """The first of the checkpoint's tensors (in its order) with no param or another shape, then
    the first param under ``prefix`` it does not provide, is a ``ValueError``."""
    for path, (shape, name) in source.leaves.items():
        if path not in target:
            raise ValueError(f"{source.key}: tensor {name} {shape} has no place in the preset's model "
                             f"(no param {path}); {source.path} is not a checkpoint of this preset")
        if tuple(shape) != tuple(target[path]):
            stacked = " (layers stacked on the first axis)" if "/layers/" in path else ""
            raise ValueError(f"{source.key}: tensor {name} -> param {path}: the checkpoint's shape is "
                             f"{tuple(shape)}, the preset needs {tuple(target[path])}{stacked}")
    if prefix is not None:
        missing = [p for p in target if (p == prefix or p.startswith(prefix + "/")) and p not in source.leaves]
        if missing:
            raise ValueError(f"{source.key}: {source.path} has no tensor for param {missing[0]} "
                             f"{tuple(target[missing[0]])} (and {len(missing) - 1} more) that the preset has")


def plan(model: UrbanVLAConfig, init: Mapping[str, str], target: Mapping[str, tuple[int, ...]]) -> InitPlan:
    """The plan of ``init`` (key -> directory, "" = unused) for ``model``, whose params have the
    shapes ``target`` (path -> shape). Reads configs, headers and metadata only."""
    unknown = sorted(set(init) - set(KEYS))
    if unknown:
        raise ValueError(f"init: unknown keys {unknown}; expected {list(KEYS)}")
    sources, assignment = [], {}
    for key in KEYS:
        path = str(init.get(key) or "")
        if not path:
            continue
        path = os.path.abspath(os.path.expanduser(path))
        if not os.path.isdir(path):
            raise ValueError(f"init.{key}: {path!r} is not a directory")
        if key == "urbanvla":
            source, run_model = _run_source(path)
            _check_numerics("init.urbanvla", run_model.llm, model.llm, ("rope_theta", "rms_norm_eps"), "llm")
            _check_fits(source, target, None)
        elif key == "vision":
            source = _vision_source(path, model)
            _check_fits(source, target, VISION)
        else:
            source, config = _part_source(f"init.{key}", key, path)
            _check_fits(source, target, PARTS[key])
            _check_part_config(f"init.{key}", key, config, model)
        sources.append(source)
        assignment.update({p: source.key for p in source.leaves})
    return InitPlan(tuple(sources), assignment, dict(target))


# ----------------------------------------------------------------------------- tokenizer


def llm_tokenizer(path: str) -> Tokenizer:
    """The tokenizer of ``init.llm``: its directory's ``tokenizer.json`` (``convert.py`` copies it)."""
    if not Path(path).expanduser().is_dir():
        raise ValueError(f"init.llm: {path!r} is not a directory")
    file = Path(path).expanduser() / TOKENIZER_FILE
    if not file.is_file():
        raise ValueError(f"init.llm: no {TOKENIZER_FILE} in {str(Path(path).expanduser())!r}; the run's tokenizer "
                         "follows the LLM (download the checkpoint's tokenizer.json beside its weights)")
    return Tokenizer.from_file(file)


def run_record(path: str) -> policy_checkpoint.PolicyRecord:
    """The policy record of the newest checkpoint of run ``path`` (``init.urbanvla``, RFT's ``init_from``)."""
    return policy_checkpoint.read_record(path, field="init.urbanvla")[0]


def describe_paths(tree) -> dict[str, tuple[int, ...]]:
    """Param path -> shape of a params tree (arrays or ``jax.ShapeDtypeStruct``)."""
    return {p: tuple(x.shape) for p, x in pytree.flatten_dict(tree).items()}
