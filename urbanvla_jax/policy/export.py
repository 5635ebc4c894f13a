"""Write a policy bundle (``policy.bundle``): the act ``jax.export``-ed per platform, with its params.

``export_bundle`` serializes the stateless act ``(params, inputs) -> trajectory`` of a
``PolicyRecord`` for a fixed batch and compute dtype, for each requested platform (lowering
needs no device of that platform), and writes it with the params (safetensors), the tokenizer,
an example observation with the act's trajectory for it, and a manifest of checksums, sealed by
the sha256 of its own fields (``bundle.manifest_sha256``). The bundle is assembled in a sibling
directory and renamed into place, so ``out`` is either the whole bundle or untouched. ``lower``
does the same on abstract params only (shapes, no weights): the dry run of a 7B export.
"""
from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from safetensors.numpy import save_file

from urbanvla_jax.file_modes import umask
from urbanvla_jax.models import presets
from urbanvla_jax.policy import bundle as bundle_lib
from urbanvla_jax.policy.checkpoint import CheckpointPolicy, PolicyRecord, abstract_params, make_act
from urbanvla_jax.pytree import flatten_dict

PLATFORMS = ("cpu", "cuda", "rocm", "tpu")
DTYPES = bundle_lib.DTYPES
# |example trajectory at load - at export| allowed by `check_example`, metres / radians.
EXAMPLE_TOLERANCE = {"float32": 1e-4, "bfloat16": 5e-2}


def check_options(batch: int, dtype: str, platforms: Sequence[str]) -> None:
    """ValueError naming the bad option, before any compute."""
    if batch < 1:
        raise ValueError(f"batch: expected >= 1, got {batch}")
    if dtype not in DTYPES:
        raise ValueError(f"dtype: expected one of {DTYPES}, got {dtype!r}")
    unknown = [p for p in platforms if p not in PLATFORMS]
    if unknown or not platforms:
        raise ValueError(f"platforms: expected a non-empty list of {PLATFORMS}, got {list(platforms)}")


def check_bundle_path(out: str | Path, *, field: str = "out") -> Path:
    """``out`` resolved, when a bundle can be written there (a new path, or an empty directory);
    else a ValueError naming ``field``."""
    path = Path(out).expanduser().resolve()
    if path.exists() and (not path.is_dir() or any(path.iterdir())):
        raise ValueError(f"{field}: {path} exists and is not an empty directory; choose a new one")
    return path


def cast_record(record: PolicyRecord, dtype: str) -> PolicyRecord:
    """The record whose model computes in ``dtype`` (float32: as trained)."""
    if dtype == "float32":
        return record
    return dataclasses.replace(record, model=presets.with_dtype(record.model, dtype))


def cast_params(params, dtype: str):
    """Floating params in ``dtype`` (as numpy on the host)."""
    target = jnp.dtype(dtype)
    return jax.tree.map(lambda x: np.asarray(jnp.asarray(x).astype(target) if jnp.issubdtype(x.dtype, jnp.floating)
                                             else x), params)


def abstract_inputs(record: PolicyRecord, batch: int) -> dict[str, jax.ShapeDtypeStruct]:
    return {k: jax.ShapeDtypeStruct(shape, jnp.dtype(dtype))
            for k, (shape, dtype) in record.inputs.input_shapes(batch).items()}


def lower(record: PolicyRecord, params_shapes, *, batch: int, platforms: Sequence[str]) -> dict:
    """platform -> ``jax.export.Exported`` act for abstract (or concrete) params and ``batch``."""
    act = jax.jit(make_act(record.model))
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype), params_shapes)
    inputs = abstract_inputs(record, batch)
    return {p: jax.export.export(act, platforms=[p])(abstract, inputs) for p in platforms}


def example_observation(record: PolicyRecord, batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """A deterministic observation batch: random camera images, the agent at the origin heading
    +x, and an L-shaped nav-app route (20 m ahead, then 20 m to the left)."""
    rng = np.random.default_rng(seed)
    h, w = record.inputs.image_size
    leg = np.linspace(0.0, 20.0, 9)
    route = np.concatenate([np.stack([leg, np.zeros_like(leg)], -1), np.stack([np.full(8, 20.0), leg[1:]], -1)])
    return {"images": rng.integers(0, 256, (batch, len(record.inputs.azimuths), h, w, 3), dtype=np.uint8),
            "gnss_pose": np.zeros((batch, 3)), "nav_route": np.broadcast_to(route, (batch, *route.shape)).copy(),
            "nav_route_len": np.full((batch,), len(route), np.int32)}


def export_bundle(out: str | Path, record: PolicyRecord, params, *, batch: int = 1, dtype: str = "float32",
                  platforms: Sequence[str] = ("cpu",), source: dict | None = None) -> Path:
    """Writes the bundle of ``record`` and ``params`` to ``out`` (must not exist, or be empty).

    ``source``: where the params came from (workdir, step), recorded in the manifest.
    """
    check_options(batch, dtype, platforms)
    if record.inputs.scene_features:
        raise ValueError("record: an oracle-perception policy (it reads the simulator's privileged scene) is not "
                         "exported; evaluate it with checkpoint:RUN in the simulator")
    out = check_bundle_path(out)
    record = cast_record(record, dtype)
    params = cast_params(params, dtype)
    exported = lower(record, params, batch=batch, platforms=platforms)
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        for platform, artifact in exported.items():
            (staging / bundle_lib.act_file(platform)).write_bytes(bytes(artifact.serialize()))
        save_file(flatten_dict(params), str(staging / bundle_lib.PARAMS))
        os.chmod(staging / bundle_lib.PARAMS, 0o666 & ~umask())          # safetensors writes it 0600
        (staging / bundle_lib.TOKENIZER).write_text(record.tokenizer_json)
        example = example_observation(record, batch)
        policy = CheckpointPolicy(record, jax.device_put(params))
        policy.reset(batch)
        np.savez(staging / bundle_lib.EXAMPLE, trajectory=policy(example), **example)
        output = exported[platforms[0]].out_avals[0]
        manifest = {
            "format": bundle_lib.BUNDLE_FORMAT,
            "jax_version": jax.__version__,
            "platforms": list(platforms),
            "batch_size": batch,
            "dtype": dtype,
            "inputs": record.inputs.to_dict(),
            "input_shapes": record.inputs.input_shapes(batch),
            "output_shape": list(output.shape),
            "example_tolerance": EXAMPLE_TOLERANCE[dtype],
            "example_platform": bundle_lib.current_platform(),
            "num_params": int(sum(np.size(x) for x in jax.tree.leaves(params))),
            "source": source or {},
            "files": {f.name: bundle_lib.sha256(f) for f in sorted(staging.iterdir())},
        }
        manifest = json.loads(json.dumps(manifest))                 # sealed as it will be read back
        manifest[bundle_lib.MANIFEST_DIGEST] = bundle_lib.manifest_sha256(manifest)
        (staging / bundle_lib.MANIFEST).write_text(json.dumps(manifest, indent=1))
        os.chmod(staging, 0o777 & ~umask())
        if out.exists():
            out.rmdir()
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def dry_run(record: PolicyRecord, *, batch: int = 1, dtype: str = "float32",
            platforms: Sequence[str] = ("cpu",)) -> dict:
    """What ``export_bundle`` would write, from shapes alone (no weights are read or made):
    per platform the serialized act's bytes, the params' count and bytes, the act's shapes."""
    check_options(batch, dtype, platforms)
    record = cast_record(record, dtype)
    from_model = abstract_params(record.model)
    target = jnp.dtype(dtype)
    params = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, target if jnp.issubdtype(x.dtype, jnp.floating)
                                                         else x.dtype), from_model)
    exported = lower(record, params, batch=batch, platforms=platforms)
    leaves = jax.tree.leaves(params)
    return {
        "platforms": {p: {"act_bytes": len(e.serialize())} for p, e in exported.items()},
        "num_params": int(sum(np.prod(x.shape) for x in leaves)),
        "params_bytes": int(sum(np.prod(x.shape) * x.dtype.itemsize for x in leaves)),
        "input_shapes": record.inputs.input_shapes(batch),
        "output_shape": list(exported[platforms[0]].out_avals[0].shape),
        "dtype": dtype,
    }

