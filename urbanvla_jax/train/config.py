"""Config files and command-line overrides: ``configs/sft.py[:arg]`` and ``--config.x.y=value``.

A config file is a Python module with ``get_config(arg) -> ml_collections.ConfigDict``. A
path that does not exist as given is looked up in ``configs/`` under the current directory,
then in the configs shipped with the package (``urbanvla_jax/configs/``, a link to the
repository's ``configs/`` that wheels carry as package data), so ``configs/sft.py`` and a bare
``sft.py`` work from any directory after any install.
"""
from __future__ import annotations

import ast
import importlib.util
import json
from collections.abc import Sequence
from pathlib import Path

import ml_collections

from urbanvla_jax.data import collect
from urbanvla_jax.sim import env as env_lib

_PACKAGE_DIR = Path(__file__).resolve().parents[1]
CONFIG_DIRS: tuple[Path, ...] = (Path("configs"), _PACKAGE_DIR / "configs")


def resolve_config_path(path: str) -> Path:
    """The config file that ``path`` names; ``ValueError`` listing the places searched."""
    given = Path(path)
    candidates = [given]
    if not given.is_absolute():
        inside = Path(*given.parts[1:]) if given.parts[0] == "configs" and len(given.parts) > 1 else given
        candidates += [d / inside for d in CONFIG_DIRS]
    for candidate in candidates:
        if candidate.is_file():
            return candidate
    raise ValueError(
        f"--config: no config file {path!r}; searched {[str(c) for c in candidates]}"
    )


def load_config(spec: str) -> ml_collections.ConfigDict:
    """Loads ``path[:arg]``: calls the file's ``get_config(arg)`` and returns the locked config."""
    path, _, arg = spec.partition(":")
    if not path:
        raise ValueError(f"--config: expected 'path/to/config.py[:arg]', got {spec!r}")
    file = resolve_config_path(path)
    module_spec = importlib.util.spec_from_file_location(f"_urbanvla_config_{file.stem}", file)
    module = importlib.util.module_from_spec(module_spec)
    try:
        module_spec.loader.exec_module(module)
    except SyntaxError as e:
        raise ValueError(f"--config: {file} is not valid Python: {e}") from None
    get_config = getattr(module, "get_config", None)
    if not callable(get_config):
        raise ValueError(f"--config: {file} defines no get_config(arg) function")
    config = get_config(arg or None)
    if not isinstance(config, ml_collections.ConfigDict):
        raise ValueError(
            f"--config: {file}:get_config must return an ml_collections.ConfigDict, "
            f"got {type(config).__name__}"
        )
    config.lock()
    return config


def flat_keys(config: ml_collections.ConfigDict, prefix: str = "") -> list[str]:
    """Dotted paths of every leaf field, sorted."""
    keys = []
    for key, value in config.items():
        name = f"{prefix}{key}"
        if isinstance(value, ml_collections.ConfigDict):
            keys += flat_keys(value, name + ".")
        else:
            keys.append(name)
    return sorted(keys)


def _parse(key: str, text: str, current):
    """``text`` as a value of the type of ``current``; ValueError naming ``key`` otherwise."""
    expected = type(current).__name__
    try:
        if isinstance(current, bool):
            lowered = text.strip().lower()
            if lowered not in ("true", "false", "1", "0"):
                raise ValueError
            return lowered in ("true", "1")
        if isinstance(current, int):
            return int(text)
        if isinstance(current, float):
            return float(text)
        if isinstance(current, str):
            return text
        if isinstance(current, (tuple, list)):
            value = ast.literal_eval(text)
            if isinstance(value, (str, int, float)):
                value = (value,)
            if not isinstance(value, (tuple, list)):
                raise ValueError
            return tuple(value)
        if current is None:
            try:
                return ast.literal_eval(text)
            except (ValueError, SyntaxError):
                return text
    except (ValueError, SyntaxError):
        pass
    raise ValueError(f"--config.{key}: expected a value of type {expected}, got {text!r}")


def apply_overrides(config: ml_collections.ConfigDict, overrides: Sequence[tuple[str, str]]):
    """Sets each ``(dotted key, text value)`` on ``config`` in place, parsed by the field's type.

    Raises:
      ValueError: unknown key (the message lists the valid ones), a key naming a whole
        section, or a value that does not parse as the field's type.
    """
    valid = flat_keys(config)
    for key, text in overrides:
        if key not in valid:
            raise ValueError(f"--config.{key}: unknown config key; valid keys are {valid}")
        *parents, leaf = key.split(".")
        section = config
        for name in parents:
            section = section[name]
        with section.unlocked():
            section[leaf] = _parse(key, text, section[leaf])
    return config


def split_override_args(argv: Sequence[str]) -> tuple[list[tuple[str, str]], list[str]]:
    """Separates ``--config.x.y=value`` / ``--config.x.y value`` from the other arguments."""
    overrides, rest = [], []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        if arg.startswith("--config."):
            key, eq, value = arg[len("--config."):].partition("=")
            if not eq:
                if i + 1 >= len(args):
                    raise ValueError(f"{arg}: missing value")
                i += 1
                value = args[i]
            overrides.append((key, value))
        else:
            rest.append(arg)
        i += 1
    return overrides, rest


def to_json(config: ml_collections.ConfigDict) -> str:
    """The resolved config as indented JSON (tuples become lists)."""
    return json.dumps(json.loads(config.to_json()), indent=2, sort_keys=True)


def from_json(text: str) -> ml_collections.ConfigDict:
    """A locked config from ``to_json`` output; lists come back as tuples, as configs define them."""

    def tuples(value):
        if isinstance(value, dict):
            return {k: tuples(v) for k, v in value.items()}
        if isinstance(value, list):
            return tuple(tuples(v) for v in value)
        return value

    config = ml_collections.ConfigDict(tuples(json.loads(text)))
    config.lock()
    return config


# Run-level values checked before anything is loaded or compiled.
POSITIVE_INTEGERS = ("steps", "batch_size", "log_every", "checkpoint_every", "keep_checkpoints",
                     "max_consecutive_skipped",
                     "data.max_tokens", "data.frame_stride", "eval.episodes", "eval.batch",
                     "eval.open_loop.episodes", "eval.open_loop.max_samples")
NON_NEGATIVE_INTEGERS = ("eval.open_loop.every",)
COMPUTE_DTYPES = ("", "float32", "bfloat16", "float16")


def _get(config, dotted: str):
    node = config
    for part in dotted.split("."):
        if part not in node:
            return None
        node = node[part]
    return node


def validate(config: ml_collections.ConfigDict) -> None:
    """``ValueError`` naming the first config key whose value is out of range (before any compute)."""
    for key in POSITIVE_INTEGERS:
        value = _get(config, key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 1):
            raise ValueError(f"config.{key}: expected an integer >= 1, got {value!r}")
    for key in NON_NEGATIVE_INTEGERS:
        value = _get(config, key)
        if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value < 0):
            raise ValueError(f"config.{key}: expected an integer >= 0, got {value!r}")
    for key, allowed in (("eval.open_loop.tasks", env_lib.TASKS),
                         ("eval.open_loop.behaviours", collect.SIM_BEHAVIOURS)):
        value = _get(config, key)
        if value is not None and (not value or any(v not in allowed for v in value)):
            raise ValueError(f"config.{key}: expected a non-empty tuple of names from {allowed}, got {value!r}")
    dtype = _get(config, "model.dtype")
    if dtype is not None and dtype not in COMPUTE_DTYPES:
        raise ValueError(f"config.model.dtype: expected one of {COMPUTE_DTYPES}, got {dtype!r}")
    rate = _get(config, "optimizer.learning_rate")
    if rate is not None and not rate > 0:
        raise ValueError(f"config.optimizer.learning_rate: expected > 0, got {rate!r}")
