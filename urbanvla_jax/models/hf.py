"""Hugging Face checkpoints (``config.json`` + ``*.safetensors``) -> our modules and params.

No torch: tensors are read with ``safetensors.numpy``. Every tensor of the
checkpoint must be consumed by exactly one parameter, with the expected shape;
anything missing, unexpected or mis-shaped raises ``ValueError`` naming it, so
nothing silently stays at random initialisation.

Each supported architecture registers a builder with ``register_architecture``;
the builder receives the parsed ``config.json`` and a ``TensorReader`` and returns
``(module, params)``. Builders live beside the model they build
(``qwen2.py``, ``vit.py``) and register themselves when ``load_pretrained``
imports the module listed for the checkpoint's architecture.
"""
from __future__ import annotations

import importlib
import json
import os
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from safetensors import safe_open

Builder = Callable[[dict, "TensorReader"], tuple[Any, dict]]
_BUILDERS: dict[str, Builder] = {}
# Module whose import registers each architecture's builder; only the one a
# checkpoint needs is imported.
_BUILDER_MODULES: dict[str, str] = {
    "Qwen2ForCausalLM": "urbanvla_jax.models.qwen2",
    "Dinov2Model": "urbanvla_jax.models.vit",
    "SiglipVisionModel": "urbanvla_jax.models.vit",
    "SiglipModel": "urbanvla_jax.models.vit",
}


def register_architecture(name: str) -> Callable[[Builder], Builder]:
    """Decorator: ``builder`` handles checkpoints whose ``architectures`` lists ``name``."""

    def wrap(builder: Builder) -> Builder:
        _BUILDERS[name] = builder
        return builder

    return wrap


class ShardedTensors(Mapping):
    """The tensors of safetensors shards, read one at a time when asked for (the files are
    memory-mapped by safetensors; nothing is held but what the caller keeps)."""

    def __init__(self, files: dict[str, str]):
        self._file_of = files                    # tensor name -> shard path
        self._handles: dict[str, Any] = {}

    def _handle(self, path: str):
        if path not in self._handles:
            self._handles[path] = safe_open(path, framework="numpy")
        return self._handles[path]

    def __getitem__(self, name: str) -> np.ndarray:
        path = self._file_of[name]
        try:
            return self._handle(path).get_tensor(name)
        except Exception as e:  # noqa: BLE001 -- safetensors raises its own error types on bad files
            raise ValueError(f"{path}: tensor {name!r} does not read ({type(e).__name__}: {e})") from None

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._handle(self._file_of[name]).get_slice(name).get_shape())

    def __iter__(self):
        return iter(self._file_of)

    def __len__(self) -> int:
        return len(self._file_of)


def stack_layers(make_layer: Callable[[int], dict], count: int) -> dict:
    """Per-layer param trees (nested dicts of arrays) stacked on a new leading layer axis, filled
    layer by layer into arrays allocated once: the peak is the stack plus one layer."""
    def alloc(tree):
        return {k: alloc(v) for k, v in tree.items()} if isinstance(tree, dict) else np.empty((count, *tree.shape), tree.dtype)

    def fill(target, tree, i):
        for k, v in tree.items():
            if isinstance(v, dict):
                fill(target[k], v, i)
            else:
                target[k][i] = v

    first = make_layer(0)
    stacked = alloc(first)
    fill(stacked, first, 0)
    del first
    for i in range(1, count):
        fill(stacked, make_layer(i), i)
    return stacked


class TensorReader:
    """Hands out a checkpoint's tensors by name and checks that all were used."""

    def __init__(self, tensors: Mapping[str, np.ndarray], source: str):
        self._tensors = tensors
        self._used: set[str] = set()
        self.source = source

    def __contains__(self, name: str) -> bool:
        return name in self._tensors

    def names(self) -> list[str]:
        return sorted(self._tensors)

    def take(self, name: str, shape: tuple[int, ...], *, transpose: bool = False) -> np.ndarray:
        """Returns tensor ``name`` as float32, optionally transposed, with ``shape`` checked.

        ``shape`` is the shape *after* the optional transpose (i.e. ours).
        """
        if name not in self._tensors:
            raise ValueError(f"{self.source}: missing tensor {name!r} (expected shape {shape})")
        if name in self._used:
            raise ValueError(f"{self.source}: tensor {name!r} consumed twice")
        array = np.asarray(self._tensors[name]).astype(np.float32, copy=False)
        if transpose:
            array = array.T
        if tuple(array.shape) != tuple(shape):
            raise ValueError(
                f"{self.source}: tensor {name!r} has shape {tuple(array.shape)}"
                f"{' after transpose' if transpose else ''}, expected {tuple(shape)}"
            )
        self._used.add(name)
        return array

    def skip(self, name: str) -> None:
        """Marks ``name`` as deliberately unused (e.g. buffers like ``position_ids``)."""
        if name in self._tensors:
            self._used.add(name)

    def _shape(self, name: str) -> tuple[int, ...]:
        tensors = self._tensors
        return tensors.shape(name) if isinstance(tensors, ShardedTensors) else tuple(np.shape(tensors[name]))

    def finish(self) -> None:
        """Raises if any tensor of the checkpoint was not consumed."""
        unused = sorted(set(self._tensors) - self._used)
        if unused:
            shown = ", ".join(f"{n} {self._shape(n)}" for n in unused[:10])
            more = f" (+{len(unused) - 10} more)" if len(unused) > 10 else ""
            raise ValueError(f"{self.source}: unexpected tensors not mapped to any parameter: {shown}{more}")


# Sizes a config.json must give as integers >= 1 when it gives them at all.
POSITIVE_SIZES = ("hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                  "num_key_value_heads", "vocab_size", "patch_size", "image_size", "num_channels")


def _load_json(path: str, what: str):
    try:
        with open(path) as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: {what} is not valid JSON ({e})") from None


def read_config(hf_dir: str) -> dict:
    """Parses ``hf_dir/config.json`` (its nested ``text_config`` / ``vision_config`` too), checking
    that the sizes it gives are integers >= 1; errors name the file and the key."""
    path = os.path.join(hf_dir, "config.json")
    if not os.path.isfile(path):
        raise ValueError(f"hf_dir: no config.json in {hf_dir!r}")
    config = _load_json(path, "config.json")
    if not isinstance(config, dict):
        raise ValueError(f"{path}: expected a JSON object, got {type(config).__name__}")
    for section, values in (("", config), *((f"{k}.", v) for k, v in config.items() if isinstance(v, dict))):
        for key in POSITIVE_SIZES:
            value = values.get(key)
            if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
                raise ValueError(f"{path}: {section}{key} must be an integer >= 1, got {value!r}")
    return config


def read_safetensors(hf_dir: str) -> ShardedTensors:
    """The tensors of a checkpoint directory, one ``*.safetensors`` file or a sharded index, read
    lazily (``ShardedTensors``); every file's header is checked here, naming a bad file."""
    if not os.path.isdir(hf_dir):
        raise ValueError(f"hf_dir: {hf_dir!r} is not a directory")
    index_path = os.path.join(hf_dir, "model.safetensors.index.json")
    if os.path.isfile(index_path):
        index = _load_json(index_path, "the shard index")
        weight_map = index.get("weight_map") if isinstance(index, dict) else None
        if not isinstance(weight_map, dict) or not all(isinstance(v, str) for v in weight_map.values()):
            raise ValueError(f"{index_path}: expected a 'weight_map' object of tensor name -> shard file")
        files = sorted(set(weight_map.values()))
    else:
        weight_map = None
        files = sorted(f for f in os.listdir(hf_dir) if f.endswith(".safetensors"))
    if not files:
        raise ValueError(
            f"hf_dir: no *.safetensors weights in {hf_dir!r} (expected model.safetensors "
            "or model.safetensors.index.json with its shards)"
        )
    file_of: dict[str, str] = {}
    for name in files:
        path = os.path.join(hf_dir, name)
        if not os.path.isfile(path):
            raise ValueError(f"hf_dir: shard {name!r} listed in the index is missing from {hf_dir!r}")
        try:
            with safe_open(path, framework="numpy") as shard:
                keys = list(shard.keys())
                for key in keys:            # a header that promises more bytes than the file has
                    shard.get_slice(key).get_shape()
            if os.path.getsize(path) < _data_end(path):
                raise ValueError("the file is shorter than its header says")
        except Exception as e:  # noqa: BLE001 -- safetensors raises its own error types on bad files
            raise ValueError(f"{path}: not a readable safetensors file ({type(e).__name__}: {e})") from None
        duplicated = set(keys) & set(file_of)
        if duplicated:
            raise ValueError(f"hf_dir: tensors {sorted(duplicated)[:5]} appear in several shards")
        file_of.update({key: path for key in keys})
    if weight_map is not None:
        missing = sorted(set(weight_map) - set(file_of))
        if missing:
            raise ValueError(f"hf_dir: index lists tensors absent from the shards: {missing[:5]}")
    return ShardedTensors(file_of)


def _data_end(path: str) -> int:
    """Bytes a safetensors file must have: 8 + its header + the last tensor's end offset."""
    with open(path, "rb") as f:
        header_size = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(header_size))
    ends = [v["data_offsets"][1] for k, v in header.items() if k != "__metadata__"]
    return 8 + header_size + max(ends, default=0)


def load_pretrained(hf_dir: str) -> tuple[Any, dict]:
    """Builds our Flax module and its params from a downloaded HF checkpoint directory.

    Supports ``Qwen2ForCausalLM``, ``Dinov2Model``, ``SiglipVisionModel`` and the
    vision tower of ``SiglipModel``.

    Returns:
      ``(module, params)``; ``module.apply({"params": params}, x)`` runs it.
    """
    config = read_config(hf_dir)
    architectures = config.get("architectures") or [config.get("model_type", "")]
    for arch in architectures:
        if arch in _BUILDER_MODULES:
            importlib.import_module(_BUILDER_MODULES[arch])
        if arch in _BUILDERS:
            reader = TensorReader(read_safetensors(hf_dir), source=hf_dir)
            module, params = _BUILDERS[arch](config, reader)
            reader.finish()
            return module, params
    raise ValueError(
        f"hf_dir: architecture {architectures} in {hf_dir!r}/config.json is not supported; "
        f"supported: {sorted(_BUILDER_MODULES)}"
    )
