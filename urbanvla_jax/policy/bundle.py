"""An exported policy bundle, run without the model code, flax or training code: ``load_bundle(DIR)``
(its imports: jax, numpy, opencv, safetensors and tokenizers).

A bundle (written by ``python -m urbanvla_jax.export``) describes itself:

    bundle.json          format, jax version, platforms, batch size, dtype, the InputSpec, the
                         act's input and output shapes, the source run and step, the example's
                         tolerance and the platform it was computed on, the sha256 of every
                         other file, and ``bundle_sha256``: the sha256 of all of that
                         (``manifest_sha256``), the bundle's identity
    act.<platform>.jaxexport   the act ``(params, inputs) -> (B, N, 3)`` trajectory (egocentric
                         metres / radians), ``jax.export``-serialized for that platform
    params.safetensors   the act's params, keys '/'-joined paths
    tokenizer.json       the run's tokenizer
    example.npz          an example observation and the trajectory the act gave for it at export

Loading needs neither ``flax`` nor the model code nor the training code: the model is in the
serialized StableHLO. Every problem (a manifest changed after export, a missing or altered file,
a manifest field missing or of another form, params of other names, shapes or dtypes than the act
takes, a platform the bundle was not exported for, another jax version, inputs of other shapes) is
one ``BundleError`` naming it, raised by ``load_bundle``; which also runs the example and compares
the trajectory with the one recorded at export, so that params that do not belong to the act are
refused there.
"""
from __future__ import annotations

import hashlib
import json
import math
import struct
import zipfile
from pathlib import Path

import jax
import numpy as np
import tokenizers
from safetensors import SafetensorError
from safetensors.numpy import load_file

from urbanvla_jax.policy.runtime import RuntimePolicy
from urbanvla_jax.policy.transforms import OBSERVATION_KEYS, InputSpec
from urbanvla_jax.pytree import flatten_dict, unflatten_dict
from urbanvla_jax.text.tokenizer import Tokenizer

BUNDLE_FORMAT = "urbanvla_jax.bundle/2"
# Bundles of this format carry no manifest digest (exported before manifests were sealed).
UNSEALED_FORMATS = ("urbanvla_jax.bundle/1",)
MANIFEST = "bundle.json"
# The manifest's field holding the sha256 of its other fields (``manifest_sha256``).
MANIFEST_DIGEST = "bundle_sha256"
PARAMS = "params.safetensors"
TOKENIZER = "tokenizer.json"
EXAMPLE = "example.npz"
DTYPES = ("float32", "bfloat16")
# |example trajectory at load - at export| allowed on a platform other than the export's (other
# kernels: TF32 matmuls on GPUs, another reduction order), metres / radians.
CROSS_PLATFORM_TOLERANCE = 5e-2
# Largest safetensors header read (the format's own limit).
MAX_HEADER_BYTES = 100_000_000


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


def manifest_sha256(manifest: dict) -> str:
    """Hex sha256 of every field of ``manifest`` but ``MANIFEST_DIGEST``, as canonical JSON (keys
    sorted, no whitespace): what ``export`` writes as ``MANIFEST_DIGEST``. It covers the files too,
    through their sha256 in ``files``."""
    fields = {k: v for k, v in manifest.items() if k != MANIFEST_DIGEST}
    return hashlib.sha256(json.dumps(fields, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def read_manifest(root: Path) -> dict:
    """The manifest of the bundle at ``root``, after checking its format and that its fields are
    those written at export (``MANIFEST_DIGEST``): before any of them is used.

    A bundle of an ``UNSEALED_FORMATS`` format (exported before manifests were sealed) is refused
    with the command that exports it again rather than loaded unverified: a bundle is rebuilt from
    its run by that one command, while a loader that accepted a manifest without a digest would
    accept any edited manifest whose digest was deleted, which is what the digest is there to
    prevent."""
    path = root / MANIFEST
    if not path.is_file():
        raise BundleError(f"bundle {root}: no {MANIFEST} (not an exported policy bundle)")
    try:
        manifest = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise BundleError(f"bundle {root}: {MANIFEST} is not valid JSON ({e})") from None
    found = manifest.get("format") if isinstance(manifest, dict) else None
    if found in UNSEALED_FORMATS:
        source = manifest.get("source")
        run = source.get("workdir") if isinstance(source, dict) and source.get("workdir") else "RUN"
        raise BundleError(f"bundle {root}: format {found!r} (exported before bundle manifests were sealed); "
                          f"expected {BUNDLE_FORMAT!r}: export it again, python -m urbanvla_jax.export "
                          f"--workdir {run} --out NEW_DIR")
    if found != BUNDLE_FORMAT:
        raise BundleError(f"bundle {root}: {MANIFEST} format is {found!r}, expected {BUNDLE_FORMAT!r}")
    sealed = manifest.get(MANIFEST_DIGEST)
    if not isinstance(sealed, str) or sealed != manifest_sha256(manifest):
        problem = f"has no {MANIFEST_DIGEST}" if sealed is None else f"does not match its {MANIFEST_DIGEST}"
        raise BundleError(f"bundle {root}: {MANIFEST} {problem}: the manifest was changed after export "
                          "(expected the fields python -m urbanvla_jax.export wrote); export the bundle again")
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


def _bad(root: Path, field: str, problem: str) -> BundleError:
    return BundleError(f"bundle {root}: {MANIFEST} {field}: {problem}")


def _is_int(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def check_manifest(root: Path, manifest: dict) -> InputSpec:
    """The manifest's ``InputSpec``, after checking every field the loader reads: present and of
    the form ``export`` writes, the input and output shapes those of the spec and batch size.
    ``BundleError`` naming the field and what was expected."""
    for name in ("platforms", "jax_version", "batch_size", "dtype", "inputs", "input_shapes", "output_shape",
                 "example_tolerance", "files"):
        if name not in manifest:
            raise _bad(root, name, "missing (a bundle written by python -m urbanvla_jax.export has it)")
    platforms, files = manifest["platforms"], manifest["files"]
    if not isinstance(platforms, list) or not platforms or not all(isinstance(p, str) for p in platforms):
        raise _bad(root, "platforms", f"expected a non-empty list of platform names, got {platforms!r}")
    if not isinstance(manifest["jax_version"], str):
        raise _bad(root, "jax_version", f"expected a version string, got {manifest['jax_version']!r}")
    batch = manifest["batch_size"]
    if not _is_int(batch) or batch < 1:
        raise _bad(root, "batch_size", f"expected an integer >= 1, got {batch!r}")
    if manifest["dtype"] not in DTYPES:
        raise _bad(root, "dtype", f"expected one of {DTYPES}, got {manifest['dtype']!r}")
    if not isinstance(files, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in files.items()):
        raise _bad(root, "files", "expected a map of file name -> sha256 hex digest")
    tolerance = manifest["example_tolerance"]
    if not isinstance(tolerance, (int, float)) or isinstance(tolerance, bool) or not 0 <= tolerance < math.inf:
        raise _bad(root, "example_tolerance", f"expected a finite number >= 0, got {tolerance!r}")
    if not isinstance(manifest["inputs"], dict):
        raise _bad(root, "inputs", f"expected the input spec as a map, got {type(manifest['inputs']).__name__}")
    try:
        spec = InputSpec.from_dict(manifest["inputs"])
    except (KeyError, TypeError, ValueError) as e:
        raise _bad(root, "inputs", f"not an input spec ({e})") from None
    expected = {k: [list(shape), dtype] for k, (shape, dtype) in spec.input_shapes(batch).items()}
    given = manifest["input_shapes"]
    if not isinstance(given, dict):
        raise _bad(root, "input_shapes", f"expected a map of input -> [shape, dtype], got {type(given).__name__}")
    if sorted(given) != sorted(expected):
        raise _bad(root, "input_shapes", f"names {sorted(given)}, expected those of the input spec {sorted(expected)}")
    for key, want in expected.items():
        if given[key] != want:
            raise _bad(root, f"input_shapes.{key}", f"{given[key]!r}, expected {want} "
                       f"(the input spec at batch_size {batch})")
    output = [batch, spec.num_waypoints, 3]
    if manifest["output_shape"] != output:
        raise _bad(root, "output_shape", f"{manifest['output_shape']!r}, expected {output} "
                   "(batch_size, the input spec's num_waypoints, 3)")
    return spec


def _check_act(root: Path, name: str, exported, manifest: dict):
    """The params' treedef and avals the deserialized act takes, after checking that it takes
    ``(params, inputs)`` of the manifest's input shapes and returns its output shape."""
    try:
        args, _ = exported.in_tree.children()
        params_tree, inputs_tree = args.children()
    except ValueError:
        raise BundleError(f"bundle {root}: {name} does not take (params, inputs): {exported.in_tree}") from None
    n = params_tree.num_leaves
    inputs = jax.tree_util.tree_unflatten(inputs_tree, exported.in_avals[n:])
    takes = {k: [list(a.shape), str(a.dtype)] for k, a in inputs.items()} if isinstance(inputs, dict) else inputs
    if takes != manifest["input_shapes"]:
        raise BundleError(f"bundle {root}: {name} takes inputs {takes}, {MANIFEST} input_shapes says "
                          f"{manifest['input_shapes']}")
    returns = [list(a.shape) for a in exported.out_avals]
    if returns != [manifest["output_shape"]]:
        raise BundleError(f"bundle {root}: {name} returns {returns}, {MANIFEST} output_shape says "
                          f"{manifest['output_shape']}")
    return params_tree, exported.in_avals[:n]


def _read_params(root: Path, path: Path, params_tree, avals) -> dict:
    """The params of ``params.safetensors`` as a nested dict of host arrays, each checked to be the
    name, shape and dtype the act takes."""
    size = path.stat().st_size
    if size < 8:
        raise BundleError(f"bundle {root}: {PARAMS}: {size} bytes, too short for a safetensors header")
    with open(path, "rb") as f:
        (claimed,) = struct.unpack("<Q", f.read(8))
    if claimed > min(size - 8, MAX_HEADER_BYTES):
        raise BundleError(f"bundle {root}: {PARAMS}: header claims {claimed} bytes, the file has {size} "
                          f"(a safetensors header is at most {MAX_HEADER_BYTES} bytes, within the file)")
    try:
        flat = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise BundleError(f"bundle {root}: {PARAMS} is not a readable safetensors file ({e})") from None
    expected = flatten_dict(jax.tree_util.tree_unflatten(params_tree, avals))
    missing, extra = sorted(set(expected) - set(flat)), sorted(set(flat) - set(expected))
    if missing or extra:
        raise BundleError(f"bundle {root}: {PARAMS} does not hold the params the act was exported with: "
                          f"missing {missing[:5]}{' ...' if len(missing) > 5 else ''}, "
                          f"unexpected {extra[:5]}{' ...' if len(extra) > 5 else ''}")
    for key, aval in expected.items():
        value = flat[key]
        if tuple(value.shape) != tuple(aval.shape) or np.dtype(value.dtype) != np.dtype(aval.dtype):
            raise BundleError(f"bundle {root}: {PARAMS} {key}: {tuple(value.shape)} {value.dtype}, the act was "
                              f"exported for {tuple(aval.shape)} {aval.dtype}")
    params = unflatten_dict(flat)
    if jax.tree.structure(params) != params_tree:
        raise BundleError(f"bundle {root}: {PARAMS} does not hold the params tree the act was exported with")
    return params


class BundlePolicy(RuntimePolicy):
    """An exported policy (the ``Policy`` protocol); ``manifest`` is its ``bundle.json``.

    ``act(inputs)`` is the compiled call alone, inputs checked against the exported shapes."""

    def __init__(self, root: Path, manifest: dict, spec: InputSpec, tokenizer: Tokenizer, exported, params, *,
                 source: dict | None = None):
        self.root, self.manifest, self.exported, self.params = root, manifest, exported, params
        self._call = jax.jit(exported.call)
        self._shapes = {k: (tuple(shape), dtype) for k, (shape, dtype) in manifest["input_shapes"].items()}
        super().__init__(spec, tokenizer, self.compiled_act, batch_size=int(manifest["batch_size"]), source=source)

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
        path = _verified(self.root, self.manifest, EXAMPLE)
        try:
            with np.load(path) as data:
                arrays = {k: data[k] for k in data.files}
        except (OSError, ValueError, zipfile.BadZipFile) as e:
            raise BundleError(f"bundle {self.root}: {EXAMPLE} is not a readable npz file ({e})") from None
        missing = sorted(set(OBSERVATION_KEYS + ("trajectory",)) - set(arrays))
        if missing:
            raise BundleError(f"bundle {self.root}: {EXAMPLE} lacks {missing}")
        return {k: arrays[k] for k in OBSERVATION_KEYS}, arrays["trajectory"]

    def check_example(self, platform: str) -> float:
        """Runs the example observation and returns the largest deviation from the trajectory
        recorded at export; ``BundleError`` when it exceeds ``example_tolerance`` (on the export's
        platform, else ``CROSS_PLATFORM_TOLERANCE`` at least). The camera history is reset after."""
        observation, expected = self.example()
        batch = int(self.manifest["batch_size"])
        self.reset(batch)
        try:
            got = self(observation)
        except BundleError:
            raise
        except ValueError as e:
            raise BundleError(f"bundle {self.root}: {EXAMPLE}: {e}") from None
        finally:
            self.reset(batch)
        if np.shape(expected) != got.shape:
            raise BundleError(f"bundle {self.root}: {EXAMPLE} trajectory is {np.shape(expected)}, "
                              f"the act returns {got.shape}")
        tolerance = float(self.manifest["example_tolerance"])
        if self.manifest.get("example_platform") != platform:
            tolerance = max(tolerance, CROSS_PLATFORM_TOLERANCE)
        deviation = float(np.max(np.abs(got - np.asarray(expected, np.float32))))
        if not deviation <= tolerance:
            raise BundleError(f"bundle {self.root}: {EXAMPLE}: the act gives trajectories up to {deviation:.3g} "
                              f"from those recorded at export (tolerance {tolerance:g}): the params do not belong "
                              "to the act, or a file was altered; load with check_example=False to skip this check")
        return deviation


def describe(root: Path, manifest: dict) -> dict:
    """What the bundle at ``root`` is (``RuntimePolicy.source``): ``{"kind": "bundle", "path",
    "bundle_sha256"`` and ``"sha256"`` (both the manifest's verified digest, ``manifest_sha256``:
    of its fields, which list the sha256 of every other file), ``"step", "run"}`` (the source run
    and step its manifest records, else None)."""
    source = manifest.get("source")
    source = source if isinstance(source, dict) else {}
    digest = manifest[MANIFEST_DIGEST]
    return {"kind": "bundle", "path": str(root), "bundle_sha256": digest, "sha256": digest,
            "step": source.get("step"), "run": source.get("workdir")}


def load_bundle(path: str | Path, *, platform: str | None = None, check_jax_version: bool = True,
                check_example: bool = True) -> BundlePolicy:
    """The policy of the bundle at ``path``, on ``platform`` (default: jax's default backend).

    ``check_jax_version``: refuse a bundle exported by another jax version (``jax.export``
    artifacts stay loadable across versions for a while, but a deployment should run what was
    tested). ``check_example``: run the example observation and refuse a bundle whose act no
    longer gives the trajectory recorded at export (``BundlePolicy.check_example``; one decision
    of compute). Raises ``BundleError`` naming what is wrong.
    """
    root = Path(path).expanduser().resolve()
    if not root.is_dir():
        raise BundleError(f"bundle {root}: not a directory")
    manifest = read_manifest(root)
    spec = check_manifest(root, manifest)
    platform = platform or current_platform()
    if platform not in manifest["platforms"]:
        raise BundleError(f"bundle {root}: exported for platforms {manifest['platforms']}, "
                          f"not for {platform!r}; export again with --platforms {platform}")
    if check_jax_version and manifest["jax_version"] != jax.__version__:
        raise BundleError(f"bundle {root}: exported with jax {manifest['jax_version']}, this is jax "
                          f"{jax.__version__}; export again with this version (or load with check_jax_version=False)")
    try:
        exported = jax.export.deserialize(bytearray(_verified(root, manifest, act_file(platform)).read_bytes()))
    except BundleError:
        raise
    except Exception as e:  # noqa: BLE001 -- any deserialization failure: the artifact is unusable here
        raise BundleError(f"bundle {root}: {act_file(platform)} does not deserialize with jax {jax.__version__} "
                          f"({type(e).__name__}: {e})") from None
    params_tree, param_avals = _check_act(root, act_file(platform), exported, manifest)
    params = jax.device_put(_read_params(root, _verified(root, manifest, PARAMS), params_tree, param_avals))
    tokenizer = Tokenizer(tokenizers.Tokenizer.from_file(str(_verified(root, manifest, TOKENIZER))))
    policy = BundlePolicy(root, manifest, spec, tokenizer, exported, params, source=describe(root, manifest))
    if check_example:
        policy.check_example(platform)
    return policy
