"""Hugging Face checkpoints (``config.json`` + ``*.safetensors``) -> our modules and params.

No torch: tensors are read with ``safetensors.numpy``. Every tensor of the
checkpoint must be consumed by exactly one parameter, with the expected shape;
anything missing, unexpected or mis-shaped raises ``ValueError`` naming it, so
nothing silently stays at random initialisation.

Each supported architecture registers a builder with ``register_architecture``;
the builder receives the parsed ``config.json`` and a ``TensorReader`` and returns
``(module, params)`` with ``LazyTensor`` leaves: ``read_pretrained`` checks a checkpoint from its
headers alone, ``load_pretrained`` also reads it. Builders live beside the model they build
(``qwen2.py``, ``vit.py``) and register themselves when ``load_pretrained``
imports the module listed for the checkpoint's architecture.
"""
from __future__ import annotations

import importlib
import json
import os
from collections.abc import Callable, Mapping
from typing import Any

import jax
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

    def __contains__(self, name) -> bool:        # Mapping's default would read the tensor
        return name in self._file_of

    def shape(self, name: str) -> tuple[int, ...]:
        return tuple(self._handle(self._file_of[name]).get_slice(name).get_shape())

    def __iter__(self):
        return iter(self._file_of)

    def __len__(self) -> int:
        return len(self._file_of)


class LazyTensor:
    """A float32 array of a checkpoint, not read until ``read()``: its shape comes from the file's
    header. ``reshape``, ``T`` and indexing give new lazy tensors (applied when read), so a builder
    describes the whole param tree, and it can be checked, before any tensor data is touched.

    ``source`` names the checkpoint tensor(s) it is made of (for error messages).
    """

    dtype = np.dtype(np.float32)

    def __init__(self, shape: tuple[int, ...], source: str, read: Callable[[], np.ndarray]):
        self.shape, self.source, self._read = tuple(int(n) for n in shape), source, read

    @property
    def nbytes(self) -> int:
        return int(np.prod(self.shape)) * self.dtype.itemsize

    def read(self) -> np.ndarray:
        """The array (float32, ``shape``); a view of the file's data where no conversion was needed."""
        return self._read()

    def reshape(self, *shape: int) -> LazyTensor:
        shape = tuple(shape[0]) if len(shape) == 1 and isinstance(shape[0], tuple) else shape
        if -1 in shape:
            known = int(np.prod([n for n in shape if n != -1]))
            shape = tuple(int(np.prod(self.shape)) // known if n == -1 else n for n in shape)
        if int(np.prod(shape)) != int(np.prod(self.shape)):
            raise ValueError(f"{self.source}: cannot reshape {self.shape} to {shape}")
        return LazyTensor(shape, self.source, lambda: self.read().reshape(shape))

    @property
    def T(self) -> LazyTensor:  # noqa: N802 -- numpy's name
        return LazyTensor(self.shape[::-1], self.source, lambda: self.read().T)

    def __getitem__(self, index) -> LazyTensor:
        shape = np.broadcast_to(np.empty((), np.uint8), self.shape)[index].shape   # no data allocated
        return LazyTensor(shape, self.source, lambda: self.read()[index])

    def __repr__(self) -> str:
        return f"LazyTensor({self.shape}, {self.source!r})"


def is_lazy(x) -> bool:
    return isinstance(x, LazyTensor)


def stack_layers(make_layer: Callable[[int], dict], count: int) -> dict:
    """Per-layer param trees (nested dicts of ``LazyTensor``) stacked on a new leading layer axis.

    Each stacked leaf, when read, is allocated once and filled layer by layer: the peak is the
    stacked leaf plus one layer's tensor.
    """
    layers = [make_layer(i) for i in range(count)]

    def stack(path: tuple[str, ...]) -> LazyTensor:
        leaves = [_at(layer, path) for layer in layers]

        def read() -> np.ndarray:
            out = np.empty((count, *leaves[0].shape), np.float32)
            for i, leaf in enumerate(leaves):
                out[i] = leaf.read()
            return out

        source = leaves[0].source if count == 1 else f"{leaves[0].source} .. {leaves[-1].source}"
        return LazyTensor((count, *leaves[0].shape), source, read)

    def build(tree, path=()):
        return {k: build(v, (*path, k)) if isinstance(v, dict) else stack((*path, k)) for k, v in tree.items()}

    return build(layers[0])


def _at(tree: dict, path: tuple[str, ...]):
    for key in path:
        tree = tree[key]
    return tree


def materialize(tree):
    """A tree of ``LazyTensor`` (and arrays) read into contiguous float32 numpy arrays, leaf by leaf."""
    return jax.tree.map(lambda x: np.ascontiguousarray(x.read() if is_lazy(x) else x), tree, is_leaf=is_lazy)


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

    def take(self, name: str, shape: tuple[int, ...], *, transpose: bool = False) -> LazyTensor:
        """Tensor ``name`` as a float32 ``LazyTensor``, optionally transposed, its ``shape`` (ours,
        i.e. after the optional transpose) checked against the file's header now."""
        if name not in self._tensors:
            raise ValueError(f"{self.source}: missing tensor {name!r} (expected shape {shape})")
        if name in self._used:
            raise ValueError(f"{self.source}: tensor {name!r} consumed twice")
        stored = self._shape(name)
        got = stored[::-1] if transpose else stored
        if tuple(got) != tuple(shape):
            raise ValueError(
                f"{self.source}: tensor {name!r} has shape {tuple(got)}"
                f"{' after transpose' if transpose else ''}, expected {tuple(shape)}"
            )
        self._used.add(name)
        tensors = self._tensors

        def read() -> np.ndarray:
            array = np.asarray(tensors[name]).astype(np.float32, copy=False)
            return array.T if transpose else array

        return LazyTensor(got, name, read)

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


def read_pretrained(hf_dir: str) -> tuple[Any, dict]:
    """Our Flax module and its params as ``LazyTensor`` leaves, from a downloaded HF checkpoint
    directory: only ``config.json`` and the safetensors headers are read, and every tensor's name
    and shape is checked (``TensorReader``).

    Supports ``Qwen2ForCausalLM``, ``Dinov2Model``, ``SiglipVisionModel`` and the vision tower of
    ``SiglipModel``.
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


def load_pretrained(hf_dir: str) -> tuple[Any, dict]:
    """``read_pretrained`` with the tensors read: ``(module, params)`` of float32 numpy arrays;
    ``module.apply({"params": params}, x)`` runs it."""
    module, params = read_pretrained(hf_dir)
    return module, materialize(params)
