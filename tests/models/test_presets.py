"""Presets: parameter counts (abstractly, no allocation) against published sizes; lookup; JSON."""
import dataclasses
import json

import flax.linen as nn
import jax
import numpy as np
import pytest

from urbanvla_jax.models import presets, urbanvla

# Published parameter counts (model cards / papers), independent of this code.
QWEN2_7B = 7.62e9  # Qwen/Qwen2-7B, embeddings and untied LM head included
DINOV2_L = 304e6  # facebook/dinov2-large (ViT-L/14)
SIGLIP_SO400M_VISION = 413e6  # google/siglip-so400m-patch14-384 vision tower


def _count(tree) -> int:
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(tree)))


def _find(tree, key: str):
    """The unique subtree stored under ``key`` anywhere in ``tree``."""
    found = []

    def walk(node):
        if isinstance(node, dict):
            for k, v in node.items():
                if k == key:
                    found.append(v)
                else:
                    walk(v)

    walk(tree)
    assert len(found) == 1, f"expected one subtree named {key!r}, found {len(found)}"
    return found[0]


def _abstract_params(config):
    model = urbanvla.UrbanVLA(config)
    boxed = jax.eval_shape(lambda rng: urbanvla.init_params(model, rng), jax.random.key(0))
    return nn.unbox(boxed)


@pytest.fixture(scope="module")
def navfom7b_params():
    return _abstract_params(presets.navfom7b())


def test_navfom7b_llm_matches_qwen2_7b(navfom7b_params):
    assert abs(_count(navfom7b_params["llm"]) / QWEN2_7B - 1) < 0.01


def test_navfom7b_vision_towers_match_published(navfom7b_params):
    dinov2 = _count(_find(navfom7b_params, "dinov2"))
    siglip = _count(_find(navfom7b_params, "siglip"))
    assert abs(dinov2 / DINOV2_L - 1) < 0.01, dinov2
    assert abs(siglip / SIGLIP_SO400M_VISION - 1) < 0.01, siglip


def test_navfom7b_patch_grids_are_24x24():
    vision = presets.navfom7b().vision
    for vit, (h, w) in ((vision.dinov2, vision.dinov2_image_size), (vision.siglip, vision.siglip_image_size)):
        assert (h // vit.patch_size, w // vit.patch_size) == (24, 24)


def test_tiny_is_under_one_million_parameters():
    assert _count(_abstract_params(presets.tiny())) < 1_000_000


def test_small_dims_shard_evenly():
    cfg = presets.small()
    llm = cfg.llm
    for value in (llm.num_heads, llm.num_kv_heads, llm.intermediate_size, llm.vocab_size,
                  cfg.vision.dinov2.num_heads, cfg.vision.siglip.num_heads, cfg.action_head_hidden,
                  cfg.value_head_hidden):
        assert value % 2 == 0
    for value in (llm.hidden_size, cfg.vision.dinov2.hidden_size, cfg.vision.siglip.hidden_size):
        assert value % 4 == 0
    assert cfg.image_size == (64, 64) and cfg.image_size[0] // cfg.vision.dinov2.patch_size == 8


def test_get_known_and_unknown_names():
    assert presets.get("tiny") == presets.tiny()
    with pytest.raises(ValueError, match=r"unknown name 'huge'.*navfom7b.*small.*tiny"):
        presets.get("huge")


@pytest.mark.parametrize("name", ["tiny", "small", "navfom7b"])
def test_config_json_round_trip(name):
    cfg = presets.get(name)
    again = urbanvla.UrbanVLAConfig.from_dict(json.loads(json.dumps(cfg.to_dict())))
    assert again == cfg


def test_config_rejects_inconsistent_values():
    cfg = presets.tiny()
    with pytest.raises(ValueError, match="value_layer"):
        dataclasses.replace(cfg, value_layer=cfg.llm.num_layers + 1)
    with pytest.raises(ValueError, match="trajectory_scale"):
        dataclasses.replace(cfg, trajectory_scale=(1.0, 0.0, 1.0))


def test_reduced_depth_navfom7b_keeps_widths_and_a_valid_value_layer(navfom7b_params):
    full = presets.navfom7b()
    model = presets.from_config({"preset": "navfom7b", "llm_layers": 4, "vision_layers": 2, "dtype": "bfloat16"})
    assert (model.llm.num_layers, model.vision.dinov2.num_layers, model.vision.siglip.num_layers) == (4, 2, 2)
    assert model.value_layer == 4 and full.value_layer == 17
    assert model.llm.hidden_size == full.llm.hidden_size and model.vision.siglip.hidden_size == 1152
    assert model.llm.dtype == "bfloat16" and model.llm.remat == full.llm.remat
    # Per Qwen2-7B layer (width d, MLP f, 4 key/value heads of 128: kv = 512): q and o d², k and v
    # d·kv, gate/up/down 3 d f, the q/k/v biases d + 2 kv and the two norms 2 d.
    params = _abstract_params(model)
    d, f, kv = 3584, 18944, 512
    per_layer = 2 * d * d + 2 * d * kv + 3 * d * f + (d + 2 * kv) + 2 * d
    assert _count(navfom7b_params["llm"]["layers"]) == 28 * per_layer
    assert _count(params["llm"]["layers"]) == 4 * per_layer
    assert presets.from_config({"preset": "small"}) == presets.small()
    with pytest.raises(ValueError, match="model.llm_layers: expected an int >= 0"):
        presets.from_config({"preset": "small", "llm_layers": -1})
