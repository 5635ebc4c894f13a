"""An exported policy bundle, run without the model code, flax or training code: ``load_bundle(DIR)``
(its imports: jax, numpy, opencv, safetensors and tokenizers).

A bundle (written by ``python -m urbanvla_jax.export``) describes itself:

    bundle.json          format, jax version, platforms, batch size, dtype, the InputSpec, the
                         act's input and output shapes, the source run and step, and the
                         sha256 of every other file
    act.<platform>.jaxexport   the act ``(params, inputs) -> (B, N, 3)`` trajectory (egocentric
                         metres / radians), ``jax.export``-serialized for that platform
    params.safetensors   the act's params, keys '/'-joined paths
    tokenizer.json       the run's tokenizer
    example.npz          an example observation and the trajectory the act gave for it at export

Loading needs neither ``flax`` nor the model code nor the training code: the model is in the
serialized StableHLO. Every problem (missing or altered file, a platform the bundle was not
exported for, another jax version, inputs of other shapes) is one ``BundleError`` naming it.
"""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import jax
import numpy as np
import tokenizers
from safetensors.numpy import load_file

from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.policy.transforms import OBSERVATION_KEYS, InputSpec
from urbanvla_jax.pytree import unflatten_dict
from urbanvla_jax.text.tokenizer import Tokenizer

BUNDLE_FORMAT = "urbanvla_jax.bundle/1"
MANIFEST = "bundle.json"
PARAMS = "params.safetensors"
TOKENIZER = "tokenizer.json"
EXAMPLE = "example.npz"


class BundleError(ValueError):
    """A bundle that cannot be run as it is, and why."""


def act_file(platform: str) -> str:
    return f"act.{platform}.jaxexport"


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 24), b""):
            digest.update(block)
    return digest.hexdigest()


def current_platform() -> str:
    """The ``jax.export`` platform name of the default backend (cpu, cuda, rocm or tpu)."""
    device = jax.devices()[0]
    if device.platform == "gpu":
        return "rocm" if "rocm" in device.client.platform_version.lower() else "cuda"
    return device.platform


def read_manifest(root: Path) -> dict:
    path = root / MANIFEST
    if not path.is_file():
        raise BundleError(f"bundle {root}: no {MANIFEST} (not an exported policy bundle)")
    try:
        manifest = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise BundleError(f"bundle {root}: {MANIFEST} is not valid JSON ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != BUNDLE_FORMAT:
        raise BundleError(f"bundle {root}: {MANIFEST} format is "
                          f"{manifest.get('format') if isinstance(manifest, dict) else None!r}, "
                          f"expected {BUNDLE_FORMAT!r}")
    return manifest


def _verified(root: Path, manifest: dict, name: str) -> Path:
    path = root / name
    if not path.is_file():
        raise BundleError(f"bundle {root}: missing file {name}")
    expected = manifest.get("files", {}).get(name)
    if expected is None:
        raise BundleError(f"bundle {root}: {MANIFEST} lists no checksum for {name}")
    if sha256(path) != expected:
        raise BundleError(f"bundle {root}: {name} does not match its sha256 in {MANIFEST} (altered or truncated)")
    return path


class BundlePolicy(RuntimePolicy):
    """An exported policy (the ``Policy`` protocol); ``manifest`` is its ``bundle.json``.

    ``act(inputs)`` is the compiled call alone, inputs checked against the exported shapes."""

    def __init__(self, root: Path, manifest: dict, spec: InputSpec, tokenizer: Tokenizer, exported, params):
        self.root, self.manifest, self.exported, self.params = root, manifest, exported, params
        self._call = jax.jit(exported.call)
        self._shapes = {k: (tuple(shape), dtype) for k, (shape, dtype) in manifest["input_shapes"].items()}
        super().__init__(spec, tokenizer, self.compiled_act, batch_size=int(manifest["batch_size"]))

    def compiled_act(self, inputs: dict[str, np.ndarray]) -> np.ndarray:
        """The exported act on model inputs of exactly the exported shapes."""
        if set(inputs) != set(self._shapes):
            raise BundleError(f"bundle {self.root}: inputs {sorted(inputs)}, expected {sorted(self._shapes)}")
        for key, (shape, dtype) in self._shapes.items():
            value = inputs[key]
            if tuple(value.shape) != shape or str(value.dtype) != dtype:
                raise BundleError(f"bundle {self.root}: input {key} is {tuple(value.shape)} {value.dtype}, "
                                  f"the act was exported for {shape} {dtype}")
        return np.asarray(self._call(self.params, inputs))

    def example(self) -> tuple[dict[str, np.ndarray], np.ndarray]:
        """(the example observation batch, the trajectory the act gave for it at export)."""
        with np.load(_verified(self.root, self.manifest, EXAMPLE)) as data:
            observation = {k: data[k] for k in OBSERVATION_KEYS}
            return observation, data["trajectory"]


def load_bundle(path: str | Path, *, platform: str | None = None, check_jax_version: bool = True) -> BundlePolicy:
    """The policy of the bundle at ``path``, on ``platform`` (default: jax's default backend).

    ``check_jax_version``: refuse a bundle exported by another jax version (``jax.export``
    artifacts stay loadable across versions for a while, but a deployment should run what was
    tested). Raises ``BundleError`` naming what is wrong.
    """
    root = Path(path).expanduser().resolve()
    if not root.is_dir():
        raise BundleError(f"bundle {root}: not a directory")
    manifest = read_manifest(root)
    platform = platform or current_platform()
    if platform not in manifest.get("platforms", []):
        raise BundleError(f"bundle {root}: exported for platforms {manifest.get('platforms')}, "
                          f"not for {platform!r}; export again with --platforms {platform}")
    if check_jax_version and manifest.get("jax_version") != jax.__version__:
        raise BundleError(f"bundle {root}: exported with jax {manifest.get('jax_version')}, this is jax "
                          f"{jax.__version__}; export again with this version (or load with check_jax_version=False)")
    try:
        spec = InputSpec.from_dict(manifest["inputs"])
    except (KeyError, TypeError, ValueError) as e:
        raise BundleError(f"bundle {root}: bad inputs spec in {MANIFEST}: {e}") from None
    try:
        exported = jax.export.deserialize(bytearray(_verified(root, manifest, act_file(platform)).read_bytes()))
    except BundleError:
        raise
    except Exception as e:  # noqa: BLE001 -- any deserialization failure: the artifact is unusable here
        raise BundleError(f"bundle {root}: {act_file(platform)} does not deserialize with jax {jax.__version__} "
                          f"({type(e).__name__}: {e})") from None
    params = jax.device_put(unflatten_dict(load_file(_verified(root, manifest, PARAMS))))
    expected_tree = exported.in_tree.children()[0].children()[0]
    if jax.tree.structure(params) != expected_tree:
        raise BundleError(f"bundle {root}: {PARAMS} does not hold the params tree the act was exported with")
    tokenizer = Tokenizer(tokenizers.Tokenizer.from_file(str(_verified(root, manifest, TOKENIZER))))
    return BundlePolicy(root, manifest, spec, tokenizer, exported, params)

