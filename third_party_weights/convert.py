"""Converts a downloaded Hugging Face checkpoint into an orbax checkpoint of our params.

    python third_party_weights/convert.py HF_DIR OUT_DIR

``HF_DIR`` holds ``config.json`` and ``*.safetensors`` (one file or a sharded index) of any
architecture ``urbanvla_jax.models.hf.load_pretrained`` supports (Qwen2ForCausalLM,
Dinov2Model, SiglipVisionModel, SiglipModel's vision tower). ``OUT_DIR`` (new or empty)
receives an orbax composite checkpoint with two items:

* ``params``: the float32 parameter pytree, as ``module.apply({"params": ...})`` takes it;
* ``module``: JSON naming our module and config classes and the config's fields, so that
  ``load_converted(OUT_DIR)`` rebuilds ``(module, params)`` without the HF files.
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import sys

import jax
import numpy as np
import orbax.checkpoint as ocp

from urbanvla_jax.models import hf, qwen2, vit


def _qualified(cls: type) -> str:
    return f"{cls.__module__}.{cls.__qualname__}"


# The only classes a converted checkpoint may name: what ``hf.load_pretrained`` builds. Nothing
# else named in the file is imported or called.
CLASSES = {_qualified(c): c for c in (qwen2.Qwen2ForCausalLM, qwen2.Qwen2Config, vit.ViT, vit.ViTConfig)}


def _resolve(qualified: str) -> type:
    if qualified not in CLASSES:
        raise ValueError(f"module: {qualified!r} is not a class this converter writes; expected one of {sorted(CLASSES)}")
    return CLASSES[qualified]


def module_description(module, hf_dir: str) -> dict:
    """JSON-able description of a module whose only attribute is a dataclass ``config``."""
    config = module.config
    return {
        "module": _qualified(type(module)),
        "config_class": _qualified(type(config)),
        "config": dataclasses.asdict(config),
        "source": os.path.abspath(hf_dir),
    }


def module_from_description(description: dict):
    """Inverse of ``module_description``."""
    config_class = _resolve(description["config_class"])
    fields = {
        f.name: tuple(v) if isinstance(v := description["config"][f.name], list) else v
        for f in dataclasses.fields(config_class)
        if f.name in description["config"]
    }
    return _resolve(description["module"])(config_class(**fields))


def _checkpointer() -> ocp.Checkpointer:
    return ocp.Checkpointer(ocp.CompositeCheckpointHandler())


def convert(hf_dir: str, out_dir: str) -> tuple[object, dict]:
    """Loads ``hf_dir`` with ``hf.load_pretrained`` and writes the checkpoint to ``out_dir``.

    Returns the ``(module, params)`` that were written.
    """
    if os.path.exists(out_dir) and (not os.path.isdir(out_dir) or os.listdir(out_dir)):
        raise ValueError(f"out_dir: {out_dir!r} exists and is not an empty directory")
    module, params = hf.load_pretrained(hf_dir)
    params = jax.tree.map(lambda x: np.asarray(x, np.float32), params)
    out_dir = os.path.abspath(out_dir)
    if os.path.isdir(out_dir):
        os.rmdir(out_dir)  # orbax creates the directory itself (atomically)
    _checkpointer().save(
        out_dir,
        args=ocp.args.Composite(
            params=ocp.args.StandardSave(params),
            module=ocp.args.JsonSave(module_description(module, hf_dir)),
        ),
    )
    return module, params


def load_converted(out_dir: str) -> tuple[object, dict]:
    """Reads a directory written by ``convert``: ``(module, params)``."""
    if not os.path.isdir(out_dir):
        raise ValueError(f"out_dir: {out_dir!r} is not a directory")
    restored = _checkpointer().restore(
        os.path.abspath(out_dir),
        args=ocp.args.Composite(params=ocp.args.StandardRestore(), module=ocp.args.JsonRestore()),
    )
    return module_from_description(restored["module"]), restored["params"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("hf_dir", help="downloaded HF checkpoint (config.json + *.safetensors)")
    parser.add_argument("out_dir", help="new or empty directory for the orbax checkpoint")
    args = parser.parse_args(argv)
    module, params = convert(args.hf_dir, args.out_dir)
    count = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(params))
    print(f"{type(module).__name__} {module.config}: {count:,} parameters -> {args.out_dir}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
