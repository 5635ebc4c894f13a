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
import math
import re
from collections.abc import Sequence
from pathlib import Path

import ml_collections

from urbanvla_jax.data import collect
from urbanvla_jax.evaluation import closed_loop
from urbanvla_jax.models import presets
from urbanvla_jax.policy import registry
from urbanvla_jax.route import roadbook
from urbanvla_jax.sim import env as env_lib
from urbanvla_jax.text import chat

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


# Run-level values checked before anything is loaded, compiled or written (``validate``). A key
# absent from a config (another task's, or an older run's) is not checked.
POSITIVE_INTEGERS = ("steps", "batch_size", "log_every", "checkpoint_every", "keep_checkpoints",
                     "max_consecutive_skipped", "data.max_tokens", "data.frame_stride", "data.videoqa_max_tokens",
                     "data.scenes", "data.frames_per_group", "eval.episodes", "eval.batch",
                     "eval.open_loop.episodes", "eval.open_loop.max_samples")
NON_NEGATIVE_INTEGERS = ("seed", "optimizer.warmup_steps", "model.llm_layers", "model.vision_layers",
                         "data.videoqa_episodes", "data.collect_seed", "data.max_steps", "data.read_threads",
                         "data.prefetch_buffer", "data.scene_seed", "data.socialnav_every", "data.rft.expert",
                         "data.rft.noisy_expert", "data.rft.policy_rollouts", "data.rft.seed", "eval.seed",
                         "eval.open_loop.every")
# Sections whose every entry is an episode count per simulator task.
EPISODE_COUNTS = ("data.episodes", "data.noisy_episodes", "data.drift_episodes", "data.dagger.episodes")
# (key, low, high, low included, high included); None = unbounded. Values must be finite numbers.
NUMBER_RANGES = (
    ("optimizer.learning_rate", 0.0, None, False, False),
    ("optimizer.end_lr_ratio", 0.0, 1.0, True, True),
    ("optimizer.weight_decay", 0.0, None, True, False),
    ("optimizer.b1", 0.0, 1.0, True, False),
    ("optimizer.b2", 0.0, 1.0, True, False),
    ("optimizer.eps", 0.0, None, False, False),
    ("optimizer.clip_norm", 0.0, None, False, False),
    ("loss.beta", 0.0, None, True, False),
    ("loss.videoqa_ratio", 0.0, 1.0, True, False),
    ("loss.walkway_aux", 0.0, None, True, False),
    ("loss.semantic", 0.0, None, True, False),
    ("loss.depth", 0.0, None, True, False),
    ("loss.geometry", 0.0, None, True, False),
    ("data.htl_probability", 0.0, 1.0, True, True),
    ("data.roadbook_shift_m", 0.0, None, True, False),
    ("data.drift.prob", 0.0, 1.0, True, True),
    ("data.drift.steps", 1.0, None, True, False),
    ("data.drift.max_m", 0.0, None, False, False),
    ("data.lateral_m", 0.0, None, True, False),
    ("data.heading_rad", 0.0, None, True, False),
    ("data.corner_fraction", 0.0, 1.0, True, True),
    ("data.corner_window_m", 0.0, None, True, False),
    ("iql.expectile", 0.0, 1.0, False, False),
    ("iql.beta", 0.0, None, True, False),
    ("iql.discount", 0.0, 1.0, True, True),
    ("iql.max_weight", 0.0, None, False, False),
    ("iql.target_update_rate", 0.0, 1.0, False, True),
)
BOOLEANS = ("data.shuffle", "data.rft.render", "eval.at_end")
# (key, allowed names): one of them.
NAMES = (("data.route_noise", env_lib.ROUTE_NOISES), ("model.preset", tuple(presets.PRESETS)),
         ("model.chat_format", ("", *chat.CHAT_FORMATS)), ("data.instruction", roadbook.INSTRUCTIONS))
# (key, allowed names, may be empty): a tuple of names from them.
NAME_TUPLES = (("eval.tasks", env_lib.TASKS, False), ("eval.splits", env_lib.SPLITS, False),
               ("eval.route_noise", env_lib.ROUTE_NOISES, False),
               ("eval.ablations", closed_loop.ABLATIONS[1:], True),
               ("eval.open_loop.tasks", env_lib.TASKS, False),
               ("eval.open_loop.behaviours", collect.SIM_BEHAVIOURS, False),
               ("data.rft.tasks", env_lib.TASKS, False))
COMPUTE_DTYPES = ("", "float32", "bfloat16", "float16")


def _get(config, dotted: str):
    node = config
    for part in dotted.split("."):
        if not isinstance(node, ml_collections.ConfigDict) or part not in node:
            return None
        node = node[part]
    return node


def _is_integer(value) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value) -> bool:
    """A finite int or float (not a bool)."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _interval(low, high, low_included: bool, high_included: bool) -> str:
    if high is None:
        return f"{'>=' if low_included else '>'} {low:g}"
    return f"in {'[' if low_included else '('}{low:g}, {high:g}{']' if high_included else ')'}"


def _in_interval(value: float, low, high, low_included: bool, high_included: bool) -> bool:
    above = value >= low if low_included else value > low
    below = high is None or (value <= high if high_included else value < high)
    return above and below


def _fail(key: str, expected: str, value):
    raise ValueError(f"config.{key}: expected {expected}, got {value!r}")


def _check_regexes(key: str, patterns) -> None:
    for pattern in patterns:
        if not isinstance(pattern, str):
            _fail(key, "regexes (strings)", pattern)
        try:
            re.compile(pattern)
        except re.error as e:
            raise ValueError(f"config.{key}: invalid regex {pattern!r}: {e}") from None


def _check_optimizer_tables(config) -> None:
    multipliers = _get(config, "optimizer.lr_multipliers")
    if multipliers is not None:
        pairs = "a tuple of (regex, multiplier >= 0) pairs"
        if not isinstance(multipliers, (tuple, list)):
            _fail("optimizer.lr_multipliers", pairs, multipliers)
        for entry in multipliers:
            if not (isinstance(entry, (tuple, list)) and len(entry) == 2 and _is_number(entry[1]) and entry[1] >= 0):
                _fail("optimizer.lr_multipliers", pairs, entry)
        _check_regexes("optimizer.lr_multipliers", [pattern for pattern, _ in multipliers])
    freeze = _get(config, "optimizer.freeze")
    if freeze is not None:
        if not isinstance(freeze, (tuple, list)):
            _fail("optimizer.freeze", "a tuple of regexes", freeze)
        _check_regexes("optimizer.freeze", freeze)


def _check_mesh(config) -> None:
    mesh = _get(config, "mesh")
    if mesh is None:
        return
    for axis, size in mesh.items():
        if not _is_integer(size) or (size < 1 and size != -1):
            _fail(f"mesh.{axis}", "an integer >= 1, or -1 (the remaining devices)", size)
    if list(mesh.values()).count(-1) > 1:
        _fail("mesh", "at most one axis of size -1", mesh.to_dict())


def _check_model(config) -> None:
    scale = _get(config, "model.trajectory_scale")
    if scale is not None and scale != () and not (
            isinstance(scale, (tuple, list)) and len(scale) == 3 and all(_is_number(s) and s > 0 for s in scale)):
        _fail("model.trajectory_scale", "() or three finite numbers > 0 (x m, y m, yaw rad)", scale)
    waypoints = _get(config, "model.roadbook_waypoints")
    if waypoints is not None and not (_is_integer(waypoints) and waypoints >= -1):
        _fail("model.roadbook_waypoints", "an integer >= 0, or -1 (the preset's)", waypoints)
    oracle = _get(config, "model.oracle_perception")
    if oracle is not None and not isinstance(oracle, bool):
        _fail("model.oracle_perception", "True or False", oracle)
    dtype = _get(config, "model.dtype")
    if dtype is not None and dtype not in COMPUTE_DTYPES:
        _fail("model.dtype", f"one of {COMPUTE_DTYPES}", dtype)


def _check_policies(config) -> None:
    for baseline in _get(config, "eval.baselines") or ():
        if not isinstance(baseline, str):
            _fail("eval.baselines", f"policy names from {registry.POLICIES}", baseline)
        registry.check_spec(baseline, field="config.eval.baselines")
    dagger = _get(config, "data.dagger.policy")
    if dagger and not any(dagger.startswith(p) and len(dagger) > len(p) for p in registry.LEARNED):
        _fail("data.dagger.policy", "'' (none), 'checkpoint:RUN' or 'bundle:DIR'", dagger)


def _check_sft_episodes(config) -> None:
    """An SFT run trains on at least one navigation dataset."""
    counts = {key: _get(config, key).to_dict() for key in EPISODE_COUNTS[:3] if _get(config, key) is not None}
    if _get(config, "data.dagger.policy"):
        counts["data.dagger.episodes"] = config.data.dagger.episodes.to_dict()
    if counts and not any(n > 0 for section in counts.values() for n in section.values()):
        _fail("data.episodes", f"at least one task with episodes > 0 in {sorted(counts)}", counts)


def validate(config: ml_collections.ConfigDict) -> None:
    """``ValueError`` naming the first config key whose value is not what the key expects, with the
    value and what was expected; run before anything is loaded, compiled or written.

    Checked: integer counts (``POSITIVE_INTEGERS``, ``NON_NEGATIVE_INTEGERS``, the episode counts of
    ``EPISODE_COUNTS``), finite numbers in their ranges (``NUMBER_RANGES``: learning rate, loss
    weights and ratios, probabilities, ...), booleans, names (``NAMES``, ``NAME_TUPLES``, policies),
    the optimizer's regex tables, the mesh's axis sizes, the model's overrides and, for an SFT run,
    that some navigation dataset has episodes. What depends on the devices (the batch split over
    them) is checked when training starts (``loop.train``).
    """
    for key in POSITIVE_INTEGERS:
        value = _get(config, key)
        if value is not None and not (_is_integer(value) and value >= 1):
            _fail(key, "an integer >= 1", value)
    for key in NON_NEGATIVE_INTEGERS:
        value = _get(config, key)
        if value is not None and not (_is_integer(value) and value >= 0):
            _fail(key, "an integer >= 0", value)
    for section in EPISODE_COUNTS:
        for task, value in (_get(config, section) or {}).items():
            if not (_is_integer(value) and value >= 0):
                _fail(f"{section}.{task}", "an integer >= 0 (episodes)", value)
    for key, low, high, low_included, high_included in NUMBER_RANGES:
        value = _get(config, key)
        if value is not None and not (_is_number(value) and _in_interval(value, low, high, low_included,
                                                                           high_included)):
            _fail(key, f"a finite number {_interval(low, high, low_included, high_included)}", value)
    for key in BOOLEANS:
        value = _get(config, key)
        if value is not None and not isinstance(value, bool):
            _fail(key, "True or False", value)
    for key, allowed in NAMES:
        value = _get(config, key)
        if value is not None and value not in allowed:
            _fail(key, f"one of {allowed}", value)
    for key, allowed, may_be_empty in NAME_TUPLES:
        value = _get(config, key)
        if value is not None and (isinstance(value, str) or not isinstance(value, (tuple, list))
                                  or (not value and not may_be_empty) or any(v not in allowed for v in value)):
            _fail(key, f"a {'' if may_be_empty else 'non-empty '}tuple of names from {allowed}", value)
    _check_optimizer_tables(config)
    _check_mesh(config)
    _check_model(config)
    _check_policies(config)
    if _get(config, "task") == "sft":
        _check_sft_episodes(config)
