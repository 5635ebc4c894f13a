"""ViT (DINOv2 / SigLIP) against the HF reference implementation.

Reference outputs come from transformers + torch (``tests/fixtures/make_vision_fixtures.py``)
on small random models; here the checkpoints are loaded with ``hf.load_pretrained``
(no torch) and compared at <= 1e-4.
"""
import dataclasses
import functools
import json
import os
import shutil

import flax.linen as nn
import jax
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from urbanvla_jax.models import converted, hf
from urbanvla_jax.models.vit import ViT, ViTConfig, bicubic_resize_matrix

FIXTURES = os.path.join(os.path.dirname(__file__), os.pardir, "fixtures")
TOLERANCE = 1e-4


@functools.cache
def loaded(name: str):
    return hf.load_pretrained(os.path.join(FIXTURES, name))


def reference(name: str) -> dict[str, np.ndarray]:
    with np.load(os.path.join(FIXTURES, name, "reference.npz"), allow_pickle=False) as z:
        return dict(z)


@functools.cache
def apply_fn(name: str, method: str):
    module, _ = loaded(name)
    if method == "all":
        # One compiled program per input: all hidden states and, separately, the penultimate.
        return jax.jit(
            lambda p, x: (
                module.apply({"params": p}, x, return_hidden_states=True),
                module.apply({"params": p}, x, -2, method=ViT.hidden_state),
            )
        )
    return jax.jit(lambda p, h: module.apply({"params": p}, h, method=ViT.pool))


CASES = [
    ("dinov2_tiny", "up"),  # 24x20 pixels: 6x5 patches from a 4x4 position grid
    ("dinov2_tiny", "down"),  # 12x8 pixels: 3x2 patches
    ("siglip_vision_tiny", "native"),
    ("siglip_vision_tiny", "interpolated"),  # 20x12, HF interpolate_pos_encoding=True
    ("siglip_full_tiny", "native"),  # vision tower of a full SiglipModel
]


@pytest.mark.parametrize("name,tag", CASES)
def test_hidden_states_match_reference(name, tag):
    module, params = loaded(name)
    ref = reference(name)
    (last, hidden_states), penultimate = apply_fn(name, "all")(params, ref[f"{tag}/pixel_values"])
    assert len(hidden_states) == module.config.num_layers + 1
    np.testing.assert_allclose(last, ref[f"{tag}/last_hidden_state"], atol=TOLERANCE, rtol=0)
    for i, h in enumerate(hidden_states):
        np.testing.assert_allclose(h, ref[f"{tag}/hidden_states_{i}"], atol=TOLERANCE, rtol=0)
    np.testing.assert_allclose(penultimate, ref[f"{tag}/hidden_states_1"], atol=TOLERANCE, rtol=0)


@pytest.mark.parametrize("name,tag", [c for c in CASES if c[0].startswith("siglip")])
def test_siglip_map_head_matches_pooler_output(name, tag):
    _, params = loaded(name)
    ref = reference(name)
    pooled = apply_fn(name, "pool")(params, ref[f"{tag}/last_hidden_state"])
    np.testing.assert_allclose(pooled, ref[f"{tag}/pooler_output"], atol=TOLERANCE, rtol=0)


def test_last_hidden_state_alone_and_dinov2_cls_first():
    module, params = loaded("dinov2_tiny")
    ref = reference("dinov2_tiny")
    last = jax.jit(lambda p, x: module.apply({"params": p}, x))(params, ref["down/pixel_values"])
    assert last.shape == (2, 1 + 3 * 2, 32)
    np.testing.assert_allclose(last, ref["down/last_hidden_state"], atol=TOLERANCE, rtol=0)


@pytest.mark.parametrize("name", ["dinov2_tiny", "siglip_vision_tiny"])
def test_init_tree_matches_checkpoint_and_is_logically_partitioned(name):
    module, params = loaded(name)
    variables = jax.eval_shape(module.init, jax.random.key(0), np.zeros((1, 3, 8, 12), np.float32))
    boxed = variables["params"]
    assert jax.tree.map(np.shape, nn.unbox(boxed)) == jax.tree.map(np.shape, params)
    leaves = jax.tree.leaves(boxed, is_leaf=lambda x: isinstance(x, nn.Partitioned))
    assert leaves and all(isinstance(x, nn.Partitioned) for x in leaves)
    layer_kernel = boxed["encoder"]["layers"]["attention"]["query"]["kernel"]
    assert layer_kernel.names == ("layers", "embed", "heads", "head_dim")


def test_bicubic_matrix_hand_values():
    # Upsampling 2 -> 4: dst 0 samples at source -0.25, i.e. base -1 and t = 0.75, taps
    # (-2, -1, 0, 1) clamped to (0, 0, 0, 1); Keys kernel with A = -0.75.
    a = -0.75
    t = 0.75
    near = lambda x: ((a + 2) * x - (a + 3)) * x * x + 1  # noqa: E731
    far = lambda x: ((a * x - 5 * a) * x + 8 * a) * x - 4 * a  # noqa: E731
    w = [far(1 + t), near(t), near(1 - t), far(2 - t)]
    expected_row0 = [w[0] + w[1] + w[2], w[3]]
    m = bicubic_resize_matrix(2, 4)
    np.testing.assert_allclose(m[0], expected_row0, atol=1e-12)
    np.testing.assert_allclose(m.sum(axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(bicubic_resize_matrix(5, 5), np.eye(5), atol=1e-12)


# ---- checkpoint accounting -----------------------------------------------------------


def tampered_copy(tmp_path, name: str, edit) -> str:
    """Copies fixture ``name`` to tmp with its tensors transformed by ``edit(dict)``."""
    out = tmp_path / name
    out.mkdir()
    shutil.copy(os.path.join(FIXTURES, name, "config.json"), out / "config.json")
    tensors = load_file(os.path.join(FIXTURES, name, "model.safetensors"))
    save_file(edit(dict(tensors)), str(out / "model.safetensors"))
    return str(out)


def test_missing_tensor_is_named(tmp_path):
    def drop(t):
        del t["encoder.layer.1.layer_scale2.lambda1"]
        return t

    with pytest.raises(ValueError, match=r"missing tensor 'encoder\.layer\.1\.layer_scale2\.lambda1'"):
        hf.load_pretrained(tampered_copy(tmp_path, "dinov2_tiny", drop))


def test_unexpected_tensor_is_named(tmp_path):
    def add(t):
        t["encoder.layers.0.self_attn.extra.weight"] = np.zeros((2, 2), np.float32)
        return t

    with pytest.raises(ValueError, match=r"unexpected tensors.*encoder\.layers\.0\.self_attn\.extra\.weight"):
        hf.load_pretrained(tampered_copy(tmp_path, "siglip_vision_tiny", add))


def test_misshaped_tensor_is_named(tmp_path):
    def reshape(t):
        t["vision_model.post_layernorm.weight"] = np.ones((31,), np.float32)
        return t

    with pytest.raises(ValueError, match=r"'vision_model\.post_layernorm\.weight' has shape \(31,\), expected \(32,\)"):
        hf.load_pretrained(tampered_copy(tmp_path, "siglip_full_tiny", reshape))


def test_unknown_tensor_beside_skipped_text_tower_is_reported(tmp_path):
    def add(t):
        t["temperature"] = np.ones((1,), np.float32)
        return t

    with pytest.raises(ValueError, match="temperature"):
        hf.load_pretrained(tampered_copy(tmp_path, "siglip_full_tiny", add))


def test_dinov2_transformers5_names_and_prefixed_siglip_vision_load(tmp_path):
    """Both naming schemes of the hub: q_proj/o_proj DINOv2, ``vision_model.``-prefixed SigLIP."""
    renames = {
        "attention.attention.query": "attention.q_proj",
        "attention.attention.key": "attention.k_proj",
        "attention.attention.value": "attention.v_proj",
        "attention.output.dense": "attention.o_proj",
    }

    def rename(t):
        out = {}
        for k, v in t.items():
            for old, new in renames.items():
                k = k.replace(old, new)
            out[k] = v
        return out

    _, params = hf.load_pretrained(tampered_copy(tmp_path, "dinov2_tiny", rename))
    assert jax.tree.all(jax.tree.map(np.array_equal, params, loaded("dinov2_tiny")[1]))

    prefixed = hf.load_pretrained(
        tampered_copy(tmp_path, "siglip_vision_tiny", lambda t: {f"vision_model.{k}": v for k, v in t.items()})
    )[1]
    assert jax.tree.all(jax.tree.map(np.array_equal, prefixed, loaded("siglip_vision_tiny")[1]))


def test_unsupported_config_option_raises():
    config = json.load(open(os.path.join(FIXTURES, "dinov2_tiny", "config.json")))
    config["use_swiglu_ffn"] = True
    with pytest.raises(ValueError, match="use_swiglu_ffn"):
        ViTConfig.from_hf(config)


# ---- bad input ------------------------------------------------------------------------


@pytest.mark.parametrize(
    "shape,dtype,message",
    [
        ((2, 16, 16, 3), np.float32, "looks like NHWC"),
        ((2, 3, 18, 16), np.float32, "multiples of the patch size 4"),
        ((2, 4, 16, 16), np.float32, "expected 3 channels"),
        ((3, 16, 16), np.float32, r"expected shape \(B, 3, H, W\)"),
        ((2, 3, 16, 16), np.uint8, "floating-point"),
    ],
)
def test_bad_pixel_values_raise_before_compute(shape, dtype, message):
    module, params = loaded("siglip_vision_tiny")
    with pytest.raises(ValueError, match=f"pixel_values.*{message}"):
        module.apply({"params": params}, np.zeros(shape, dtype))


# ---- third_party_weights/convert.py ----------------------------------------------------


def load_convert_script():
    import importlib.util

    path = os.path.join(os.path.dirname(__file__), os.pardir, os.pardir, "third_party_weights", "convert.py")
    spec = importlib.util.spec_from_file_location("convert_weights", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    return script


def test_convert_writes_orbax_checkpoint_that_reloads_identically(tmp_path):
    script = load_convert_script()
    out = tmp_path / "dinov2_orbax"
    assert script.main([os.path.join(FIXTURES, "dinov2_tiny"), str(out)]) == 0
    module, params = converted.load(str(out))
    original_module, original = loaded("dinov2_tiny")
    assert module == original_module and isinstance(module.config, ViTConfig)
    assert jax.tree.structure(params) == jax.tree.structure(original)
    for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(original)):
        assert a.dtype == np.float32
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="out_dir: .* exists and is not an empty directory"):
        script.convert(os.path.join(FIXTURES, "dinov2_tiny"), str(out))


def test_sharded_over_data_fsdp_tensor_mesh_equals_single_device():
    from urbanvla_jax.parallel import mesh as mesh_lib

    if jax.device_count() < 8:
        pytest.skip("needs the 8 host devices of tests/conftest.py")
    module, params = loaded("siglip_vision_tiny")
    x = np.concatenate([reference("siglip_vision_tiny")["native/pixel_values"]] * 4)
    forward = apply_fn("siglip_vision_tiny", "all")
    (single, _), _ = forward(params, x)
    mesh = mesh_lib.make_mesh({"data": 2, "fsdp": 2, "tensor": 2})
    with mesh_lib.use_mesh(mesh):
        abstract = jax.eval_shape(module.init, jax.random.key(0), x)["params"]
        sharded = jax.device_put(params, nn.unbox(mesh_lib.tree_shardings(mesh, abstract)))
        kernel = sharded["encoder"]["layers"]["attention"]["query"]["kernel"]
        assert kernel.sharding.spec == jax.sharding.PartitionSpec(None, "fsdp", "tensor", None)
        xs = jax.device_put(x, mesh_lib.logical_sharding(mesh, ("batch", None, None, None)))
        (out, _), _ = jax.jit(forward)(sharded, xs)
    np.testing.assert_allclose(out, single, atol=1e-5, rtol=0)


def test_sharded_safetensors_index_loads_like_single_file(tmp_path):
    tensors = load_file(os.path.join(FIXTURES, "dinov2_tiny", "model.safetensors"))
    names = sorted(tensors)
    shards = {"model-00001-of-00002.safetensors": names[::2], "model-00002-of-00002.safetensors": names[1::2]}
    shutil.copy(os.path.join(FIXTURES, "dinov2_tiny", "config.json"), tmp_path / "config.json")
    for shard, shard_names in shards.items():
        save_file({n: tensors[n] for n in shard_names}, str(tmp_path / shard))
    weight_map = {n: shard for shard, shard_names in shards.items() for n in shard_names}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    _, params = hf.load_pretrained(str(tmp_path))
    assert jax.tree.all(jax.tree.map(np.array_equal, params, loaded("dinov2_tiny")[1]))


# config.json fields of the real checkpoints (only the keys they set; the rest are HF defaults).
DINOV2_LARGE = {
    "architectures": ["Dinov2Model"], "model_type": "dinov2", "hidden_size": 1024, "num_hidden_layers": 24,
    "num_attention_heads": 16, "mlp_ratio": 4, "patch_size": 14, "image_size": 518, "hidden_act": "gelu",
    "layerscale_value": 1.0, "layer_norm_eps": 1e-6, "qkv_bias": True, "use_swiglu_ffn": False,
}
SIGLIP_SO400M = {
    "architectures": ["SiglipModel"], "model_type": "siglip",
    "text_config": {"hidden_size": 1152, "intermediate_size": 4304, "num_attention_heads": 16, "num_hidden_layers": 27},
    "vision_config": {
        "hidden_size": 1152, "image_size": 384, "intermediate_size": 4304, "model_type": "siglip_vision_model",
        "num_attention_heads": 16, "num_hidden_layers": 27, "patch_size": 14,
    },
}


@pytest.mark.parametrize(
    "config_json,published",
    [
        (DINOV2_LARGE, 304.37e6),  # HF facebook/dinov2-large: 304,368,640 incl. the unused mask_token
        (SIGLIP_SO400M, 428.23e6),  # HF SiglipVisionModel so400m/14-384, MAP head included
    ],
)
def test_real_checkpoint_configs_give_published_parameter_counts(config_json, published):
    config = ViTConfig.from_hf(config_json)
    shapes = jax.eval_shape(ViT(config).init, jax.random.key(0), jax.ShapeDtypeStruct((1, 3, 336, 336), np.float32))
    count = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(nn.unbox(shapes)))
    assert abs(count - published) / published < 0.001
    assert config.position_grid == (37 if config.variant == "dinov2" else 27)


@pytest.mark.parametrize("name", ["dinov2_tiny", "siglip_vision_tiny"])
def test_bfloat16_compute_tracks_float32_reference(name):
    # float32 params (LayerScale included) must not promote the bfloat16 scan carry.
    import dataclasses

    module, params = loaded(name)
    ref = reference(name)
    tag = "up" if name.startswith("dinov2") else "native"
    bf16 = ViT(dataclasses.replace(module.config, dtype="bfloat16"))
    out = jax.jit(lambda p, x: bf16.apply({"params": p}, x))(params, ref[f"{tag}/pixel_values"])
    assert out.dtype == jax.numpy.bfloat16
    want = ref[f"{tag}/last_hidden_state"]
    err = np.max(np.abs(np.asarray(out, np.float32) - want)) / np.max(np.abs(want))
    assert err < 0.05


def test_a_converted_checkpoint_naming_another_class_is_refused(tmp_path):
    description = {"module": "os.system", "config_class": "urbanvla_jax.models.vit.ViTConfig", "config": {}}
    with pytest.raises(ValueError, match="'os.system' is not a class this converter writes"):
        converted.module_from_description(description)
    description = {"module": "urbanvla_jax.models.vit.ViT", "config_class": "subprocess.Popen", "config": {}}
    with pytest.raises(ValueError, match="'subprocess.Popen' is not a class"):
        converted.module_from_description(description)


@pytest.mark.parametrize("name,tag", [CASES[0]])
def test_unrolled_layers_match_reference_and_the_scan(name, tag):
    """``unroll_layers`` changes the program's layout only: HF's outputs and the scan's gradients."""
    module, params = loaded(name)
    pixels = reference(name)[f"{tag}/pixel_values"]
    unrolled = ViT(dataclasses.replace(module.config, unroll_layers=True))
    last, hidden_states = unrolled.apply({"params": params}, pixels, return_hidden_states=True)
    np.testing.assert_allclose(last, reference(name)[f"{tag}/last_hidden_state"], atol=TOLERANCE, rtol=0)
    assert len(hidden_states) == module.config.num_layers + 1

    def loss(m):
        return lambda p: jax.numpy.sum(m.apply({"params": p}, pixels) ** 2)

    for got, want in zip(jax.tree.leaves(jax.jit(jax.grad(loss(unrolled)))(params)),
                         jax.tree.leaves(jax.jit(jax.grad(loss(module)))(params))):
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
