"""Imports run one way down the layers (read from the source, so no import is executed)."""
import ast
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "urbanvla_jax"

# Module (path prefix under urbanvla_jax/) -> package prefixes it must never import.
FORBIDDEN = {
    "data/": ("urbanvla_jax.train", "urbanvla_jax.evaluation", "urbanvla_jax.serving", "urbanvla_jax.export"),
    "evaluation/": ("urbanvla_jax.train", "urbanvla_jax.data", "urbanvla_jax.export", "urbanvla_jax.serving"),
    "policy/": ("urbanvla_jax.train", "urbanvla_jax.data", "urbanvla_jax.evaluation", "urbanvla_jax.export",
                "urbanvla_jax.serving.server", "urbanvla_jax.serving.robot"),
    "sim/": ("urbanvla_jax.train", "urbanvla_jax.data", "urbanvla_jax.policy", "urbanvla_jax.evaluation"),
    "models/": ("urbanvla_jax.train", "urbanvla_jax.data", "urbanvla_jax.policy", "urbanvla_jax.sim"),
    "route/": ("urbanvla_jax.train", "urbanvla_jax.data", "urbanvla_jax.policy", "urbanvla_jax.models"),
    "text/": ("urbanvla_jax.train", "urbanvla_jax.data", "urbanvla_jax.policy", "urbanvla_jax.models"),
    "runs/": ("urbanvla_jax.train", "urbanvla_jax.policy", "urbanvla_jax.data"),
    "serving/": ("urbanvla_jax.train", "urbanvla_jax.evaluation"),
    "keys.py": ("urbanvla_jax",),
}
# What a robot or server loads to run a bundle: no model code, no flax, no training code.
LIGHT = ("policy/__init__.py", "policy/bundle.py", "policy/runtime.py", "policy/transforms.py",
         "policy/protocol.py", "pytree.py")
HEAVY = ("flax", "urbanvla_jax.models", "urbanvla_jax.policy.checkpoint", "urbanvla_jax.policy.export",
         "urbanvla_jax.policy.registry", "optax", "orbax")


def _imports(path: Path) -> list[tuple[str, bool]]:
    """(imported module, at module level?) for every import statement of a file."""
    tree = ast.parse(path.read_text(), str(path))
    top = {id(node) for node in tree.body}
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(a.name, id(node) in top) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found += [(f"{node.module}.{a.name}", id(node) in top) for a in node.names]
    return found


def _modules():
    return sorted(p for p in PACKAGE.rglob("*.py"))


@pytest.mark.parametrize("prefix", sorted(FORBIDDEN))
def test_no_module_imports_a_layer_above_it(prefix):
    bad = [(str(p.relative_to(PACKAGE)), name) for p in _modules() if str(p.relative_to(PACKAGE)).startswith(prefix)
           for name, _ in _imports(p) if name.startswith(FORBIDDEN[prefix])]
    assert bad == []


def test_the_bundle_runtime_imports_no_model_or_training_code():
    bad = [(str(p.relative_to(PACKAGE)), name) for p in _modules() if str(p.relative_to(PACKAGE)) in LIGHT
           for name, _ in _imports(p) if name.startswith(HEAVY)]
    assert bad == []


def test_the_robot_side_client_needs_no_jax():
    for name in ("serving/client.py", "serving/wire.py"):
        imported = [m for m, _ in _imports(PACKAGE / name)]
        assert not [m for m in imported if m.startswith(("jax", "flax", "urbanvla_jax.policy", "urbanvla_jax.models"))]
        outside = [m for m in imported if m.split(".")[0] not in sys.stdlib_module_names
                   and not m.startswith(("numpy", "msgpack", "websockets", "urbanvla_jax.serving.wire",
                                         "urbanvla_jax.keys"))]
        assert not outside, f"{name} imports {outside}: beyond the standard library, numpy, msgpack, websockets"


def test_the_package_imports_its_own_modules_at_module_level_only():
    local = [(str(p.relative_to(PACKAGE)), name) for p in _modules()
             for name, at_top in _imports(p) if not at_top and name.startswith("urbanvla_jax")]
    assert local == []
