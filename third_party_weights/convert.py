"""Converts a downloaded Hugging Face checkpoint into an orbax checkpoint of our params.

    python third_party_weights/convert.py HF_DIR OUT_DIR

``HF_DIR`` holds ``config.json`` and ``*.safetensors`` (one file or a sharded index) of any
architecture ``urbanvla_jax.models.hf.load_pretrained`` supports (Qwen2ForCausalLM,
Dinov2Model, SiglipVisionModel, SiglipModel's vision tower). ``OUT_DIR`` (new or empty)
receives an orbax composite checkpoint with two items:

* ``params``: the float32 parameter pytree, as ``module.apply({"params": ...})`` takes it;
* ``module``: JSON naming our module and config classes and the config's fields, so that
  ``urbanvla_jax.models.converted.load(OUT_DIR)`` rebuilds ``(module, params)`` without the HF
  files;

and a copy of ``HF_DIR``'s tokenizer files when it has them (an LLM's ``tokenizer.json``), so that
``init.llm`` of a training config may name ``OUT_DIR`` in place of ``HF_DIR``.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys

import jax
import numpy as np

from urbanvla_jax.models import converted, hf

# Files of an HF directory that describe its tokenizer; copied as they are.
TOKENIZER_FILES = ("tokenizer.json", "tokenizer_config.json", "chat_template.jinja")


def convert(hf_dir: str, out_dir: str) -> tuple[object, dict]:
    """Loads ``hf_dir`` with ``hf.load_pretrained`` and writes the checkpoint to ``out_dir``.

    Returns the ``(module, params)`` that were written.
    """
    if os.path.exists(out_dir) and (not os.path.isdir(out_dir) or os.listdir(out_dir)):
        raise ValueError(f"out_dir: {out_dir!r} exists and is not an empty directory")
    module, params = hf.load_pretrained(hf_dir)
    out_dir = os.path.abspath(out_dir)
    if os.path.isdir(out_dir):
        os.rmdir(out_dir)  # orbax creates the directory itself (atomically)
    converted.save(out_dir, module, params, hf_dir)
    for name in TOKENIZER_FILES:
        if os.path.isfile(os.path.join(hf_dir, name)):
            shutil.copyfile(os.path.join(hf_dir, name), os.path.join(out_dir, name))
    return module, params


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
