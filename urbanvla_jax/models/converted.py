"""Converted checkpoints: a Hugging Face model's params as an orbax checkpoint of ours.

``third_party_weights/convert.py HF_DIR OUT_DIR`` writes one; ``init.llm`` / ``init.dinov2`` /
``init.siglip`` of a training config may name one instead of the Hugging Face directory. The
directory is an orbax composite checkpoint with two items:

* ``params``: the float32 parameter pytree, as ``module.apply({"params": ...})`` takes it;
* ``module``: JSON naming our module and config classes and the config's fields (and the source
  directory), so that ``read`` rebuilds the module without the HF files.

Only the classes in ``CLASSES`` may be named; nothing else in the file is imported or called. A
``tokenizer.json`` beside the items (copied by the converter from the HF directory) travels with it.
"""
from __future__ import annotations

import dataclasses
import os
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from urbanvla_jax.models import qwen2, vit


def _qualified(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


CLASSES = {_qualified(c): c for c in (qwen2.Qwen2ForCausalLM, qwen2.Qwen2Config, vit.ViT, vit.ViTConfig)}


def _resolve(qualified: str) -> type:
    if qualified not in CLASSES:
        raise ValueError(f"module: {qualified!r} is not a class this converter writes; "
                         f"expected one of {sorted(CLASSES)}")
    return CLASSES[qualified]


def module_description(module, source: str) -> dict:
    """JSON-able description of a module whose only attribute is a dataclass ``config``."""
    config = module.config
    return {
        "module": _qualified(type(module)),
        "config_class": _qualified(type(config)),
        "config": dataclasses.asdict(config),
        "source": os.path.abspath(source),
    }


def module_from_description(description: dict):
    """Inverse of ``module_description``; only ``CLASSES`` are accepted."""
    config_class = _resolve(description["config_class"])
    fields = {
        f.name: tuple(v) if isinstance(v := description["config"][f.name], list) else v
        for f in dataclasses.fields(config_class)
        if f.name in description["config"]
    }
    return _resolve(description["module"])(config_class(**fields))


def _checkpointer() -> ocp.Checkpointer:
    return ocp.Checkpointer(ocp.CompositeCheckpointHandler())


def is_converted(path: str) -> bool:
    """Whether ``path`` looks like a converted checkpoint (has its ``module`` item)."""
    return os.path.isdir(os.path.join(path, "module"))


def save(out_dir: str, module, params, source: str) -> None:
    """Writes ``params`` (cast to float32) and ``module``'s description to the new ``out_dir``."""
    params = jax.tree.map(lambda x: np.asarray(x, np.float32), params)
    _checkpointer().save(
        os.path.abspath(out_dir),
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(params),
            module=ocp.args.JsonSave(module_description(module, source)),
        ),
    )


def read(path: str) -> tuple[Any, Any]:
    """``(module, abstract params)`` of a converted checkpoint: the params as
    ``jax.ShapeDtypeStruct`` leaves, from the checkpoint's metadata (no tensor is read)."""
    if not os.path.isdir(path):
        raise ValueError(f"converted checkpoint: {path!r} is not a directory")
    path = os.path.abspath(path)
    description = _checkpointer().restore(path, args=ocp.args.Composite(module=ocp.args.JsonRestore()))["module"]
    metadata = ocp.StandardCheckpointer().metadata(os.path.join(path, "params")).item_metadata
    abstract = jax.tree.map(lambda m: jax.ShapeDtypeStruct(tuple(m.shape), m.dtype), metadata)
    return module_from_description(description), abstract


def restore(path: str, target) -> Any:
    """The params of a converted checkpoint onto ``target`` (its ``jax.ShapeDtypeStruct`` leaves
    carry the shardings each array is read onto)."""
    restored = _checkpointer().restore(
        os.path.abspath(path), args=ocp.args.Composite(params=ocp.args.StandardRestore(target)))
    return restored["params"]


def load(path: str) -> tuple[Any, dict]:
    """``(module, params)`` of a converted checkpoint, the params as numpy arrays."""
    module, abstract = read(path)
    device = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    target = jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=device), abstract)
    return module, jax.tree.map(np.asarray, restore(path, target))
