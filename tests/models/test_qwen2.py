"""Qwen2 decoder: parity with HF transformers (fixtures), KV cache, padding, input checks."""
import dataclasses
import functools
import json
import os
import shutil

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from urbanvla_jax.models import hf, qwen2
from urbanvla_jax.parallel import mesh as mesh_lib

FIXTURES = os.path.join(os.path.dirname(os.path.dirname(__file__)), "fixtures")
CONFIGS = ("gqa_untied", "gqa_tied", "mha")


def fixture_dir(name: str) -> str:
    return os.path.join(FIXTURES, f"qwen2_{name}")


@functools.cache
def load(name: str):
    """``hf.load_pretrained`` of a fixture, once per test run."""
    return hf.load_pretrained(fixture_dir(name))


def reference(name: str) -> dict:
    with np.load(os.path.join(fixture_dir(name), "inputs_outputs.npz"), allow_pickle=False) as data:
        return dict(data)


@pytest.mark.parametrize("name", CONFIGS)
def test_logits_and_hidden_states_match_hf(name):
    module, params = load(name)
    ref = reference(name)
    logits, hidden_states = module.apply(
        {"params": params}, ref["input_ids"], ref["attention_mask"], return_hidden_states=True
    )
    valid = ref["attention_mask"]
    assert logits.dtype == jnp.float32 and logits.shape == ref["logits"].shape
    # Outputs at pad positions are unspecified (HF and we differ there by design).
    np.testing.assert_allclose(np.asarray(logits)[valid], ref["logits"][valid], atol=1e-4, rtol=0)
    assert len(hidden_states) == ref["hidden_states"].shape[0] == module.config.num_layers + 1
    for index, (ours, theirs) in enumerate(zip(hidden_states, ref["hidden_states"])):
        np.testing.assert_allclose(np.asarray(ours)[valid], theirs[valid], atol=1e-4, rtol=0,
                                   err_msg=f"hidden_states[{index}]")


def test_config_from_hf_fixture():
    with open(os.path.join(fixture_dir("gqa_tied"), "config.json")) as f:
        cfg = qwen2.Qwen2Config.from_hf(json.load(f))
    assert (cfg.vocab_size, cfg.hidden_size, cfg.num_layers, cfg.num_heads, cfg.num_kv_heads) == (256, 64, 3, 4, 2)
    assert cfg.tie_word_embeddings and cfg.rope_theta == 10000.0 and cfg.head_dim == 16


def test_params_carry_logical_axes_with_stacked_layers():
    cfg = qwen2.Qwen2Config(vocab_size=32, hidden_size=16, intermediate_size=24, num_layers=2,
                            num_heads=4, num_kv_heads=2)
    boxed = jax.eval_shape(qwen2.Qwen2ForCausalLM(cfg).init, jax.random.key(0), jnp.zeros((1, 2), jnp.int32))
    names = jax.tree.map(lambda p: p.names, boxed["params"]["model"],
                         is_leaf=lambda x: hasattr(x, "names"))
    assert names["layers"]["self_attn"]["k_proj"]["kernel"] == ("layers", "embed", "kv_heads", "head_dim")
    assert names["layers"]["mlp"]["down_proj"]["kernel"] == ("layers", "mlp", "embed")
    assert names["embed_tokens"]["embedding"] == ("vocab", "embed")
    assert names["lm_head"]["kernel"] == ("embed", "vocab")
    assert boxed["params"]["model"]["layers"]["mlp"]["up_proj"]["kernel"].value.shape == (2, 16, 24)


def _full_logits(model, ids, mask):
    return model.logits(model(model.embed(ids), mask).last_hidden_state)


def _cached_logits(model, ids, mask, cache):
    out = model(model.embed(ids), mask, cache=cache)
    return model.logits(out.last_hidden_state), out.cache


@pytest.mark.parametrize("remat,unroll", [("none", False), ("full", False), ("none", True)])
def test_kv_cache_prefill_then_extend_equals_full_forward(remat, unroll):
    name = "gqa_untied"
    module, params = load(name)
    ref = reference(name)
    cfg = dataclasses.replace(module.config, remat=remat, unroll_layers=unroll)
    model = qwen2.Qwen2Model(cfg)
    variables = {"params": params["model"]}
    ids, mask = ref["input_ids"], ref["attention_mask"]
    # Row 1 is right-padded in the fixture; decoding continues left-padded/unpadded rows only.
    ids, mask = ids[[0, 2]], mask[[0, 2]]
    full = model.apply(variables, ids, mask, method=_full_logits)
    np.testing.assert_allclose(np.asarray(full)[mask], ref["logits"][[0, 2]][mask], atol=1e-4, rtol=0)

    step = jax.jit(lambda v, i, m, c: model.apply(v, i, m, c, method=_cached_logits))
    prefill = 7
    cache = qwen2.init_cache(cfg, batch_size=2, max_length=16)
    logits, cache = step(variables, ids[:, :prefill], mask[:, :prefill], cache)
    pieces = [logits]
    for t in range(prefill, ids.shape[1]):
        logits, cache = step(variables, ids[:, t:t + 1], mask[:, t:t + 1], cache)
        pieces.append(logits)
    decoded = np.asarray(jnp.concatenate(pieces, axis=1))
    assert int(cache.index) == ids.shape[1]
    np.testing.assert_array_equal(np.asarray(cache.mask)[:, :ids.shape[1]], mask)
    np.testing.assert_allclose(decoded[mask], np.asarray(full)[mask], atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", ["gqa_untied"])
def test_unrolled_layers_match_hf_and_the_scan(name):
    """``unroll_layers`` changes the program's layout only: HF's logits and the scan's gradients."""
    module, params = load(name)
    ref = reference(name)
    unrolled = qwen2.Qwen2ForCausalLM(dataclasses.replace(module.config, unroll_layers=True))
    ids, mask = ref["input_ids"], ref["attention_mask"]
    logits = unrolled.apply({"params": params}, ids, mask)
    np.testing.assert_allclose(np.asarray(logits)[mask], ref["logits"][mask], atol=1e-4, rtol=0)

    def loss(m):
        return lambda p: jnp.sum(jnp.where(mask[..., None], m.apply({"params": p}, ids, mask), 0.0) ** 2)

    for got, want in zip(jax.tree.leaves(jax.jit(jax.grad(loss(unrolled)))(params)),
                         jax.tree.leaves(jax.jit(jax.grad(loss(module)))(params))):
        np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("remat", ["none", "full"])
def test_last_token_states_match_hf_hidden_states(remat):
    """The per-layer states at the last position alone, without stacking (B, L, D) per layer."""
    name = "gqa_untied"
    module, params = load(name)
    ref = reference(name)
    model = qwen2.Qwen2Model(dataclasses.replace(module.config, remat=remat))
    rows = [0, 2]  # row 1 is right-padded in the fixture: its last position is a pad
    ids, mask = ref["input_ids"][rows], ref["attention_mask"][rows]

    def forward(m, **flags):
        return m(m.embed(ids), mask, **flags)

    out = model.apply({"params": params["model"]}, method=functools.partial(forward, return_last_token_states=True))
    assert out.hidden_states is None
    assert len(out.last_token_states) == model.config.num_layers + 1
    for index, ours in enumerate(out.last_token_states):
        assert ours.shape == (2, model.config.hidden_size)
        np.testing.assert_allclose(np.asarray(ours), ref["hidden_states"][index][rows, -1], atol=1e-4, rtol=0,
                                   err_msg=f"last_token_states[{index}]")
    both = model.apply({"params": params["model"]}, method=functools.partial(
        forward, return_hidden_states=True, return_last_token_states=True))
    for ours, full in zip(both.last_token_states, both.hidden_states):
        np.testing.assert_array_equal(np.asarray(ours), np.asarray(full)[:, -1])


def test_padding_does_not_change_valid_outputs():
    """A left-padded copy of a sequence gives the same logits as the unpadded one."""
    module, params = load("mha")
    ref = reference("mha")
    ids = ref["input_ids"][2]
    padded_ids = np.concatenate([np.full(5, 7, np.int32), ids])[None]
    padded_mask = np.concatenate([np.zeros(5, bool), np.ones(ids.size, bool)])[None]
    padded = module.apply({"params": params}, padded_ids, padded_mask)
    assert np.all(np.isfinite(np.asarray(padded)))
    np.testing.assert_allclose(np.asarray(padded)[0, 5:], ref["logits"][2], atol=1e-4, rtol=0)


def test_positions_default_and_relative_invariance():
    """Default positions are cumsum(mask) - 1; RoPE only sees offsets, so a uniform shift is a no-op."""
    module, params = load("gqa_tied")
    ref = reference("gqa_tied")
    model = qwen2.Qwen2Model(module.config)
    variables = {"params": params["model"]}

    def run(m, ids, mask, positions):
        return m.logits(m(m.embed(ids), mask, positions=positions).last_hidden_state)

    ids, mask, positions = ref["input_ids"], ref["attention_mask"], ref["position_ids"]
    default = np.asarray(model.apply(variables, ids, mask, None, method=run))
    explicit = np.asarray(model.apply(variables, ids, mask, positions, method=run))
    np.testing.assert_array_equal(explicit, default)
    shifted = np.asarray(model.apply(variables, ids, mask, positions + 5, method=run))
    np.testing.assert_allclose(shifted[mask], ref["logits"][mask], atol=1e-4, rtol=0)
    stretched = np.asarray(model.apply(variables, ids, mask, 2 * positions, method=run))
    assert np.abs(stretched[mask] - ref["logits"][mask]).max() > 1e-3


@pytest.mark.parametrize(
    "ids, match",
    [
        (np.array([[1, 2, 256]], np.int32), r"input_ids: token ids must lie in \[0, 256\), got values in \[1, 256\]"),
        (np.array([[-1, 2]], np.int32), r"input_ids: token ids must lie in \[0, 256\)"),
        (np.array([[1.0, 2.0]], np.float32), r"input_ids: expected an integer dtype, got float32"),
        (np.array([1, 2], np.int32), r"input_ids: expected shape \(\?, \?\), got \(2,\)"),
    ],
)
def test_bad_token_ids_raise(ids, match):
    module, params = load("gqa_tied")
    with pytest.raises(ValueError, match=match):
        module.apply({"params": params}, ids)


def test_bad_shapes_raise():
    module, params = load("gqa_tied")
    model = qwen2.Qwen2Model(module.config)
    variables = {"params": params["model"]}
    with pytest.raises(ValueError, match=r"attention_mask: expected shape \(1, 3\), got \(1, 4\)"):
        module.apply({"params": params}, np.ones((1, 3), np.int32), np.ones((1, 4), bool))
    with pytest.raises(ValueError, match=r"inputs_embeds: expected shape \(\?, \?, 64\), got \(1, 3, 32\)"):
        model.apply(variables, jnp.zeros((1, 3, 32)), jnp.ones((1, 3), bool))
    cache = qwen2.init_cache(module.config, batch_size=1, max_length=4)
    with pytest.raises(ValueError, match=r"cache: writing 5 tokens at slot 0 overflows its 4 slots"):
        model.apply(variables, jnp.zeros((1, 5, 64)), jnp.ones((1, 5), bool), cache=cache)
    with pytest.raises(ValueError, match=r"cache.key: expected shape \(3, 2, \?, 2, 16\)"):
        model.apply(variables, jnp.zeros((2, 1, 64)), jnp.ones((2, 1), bool), cache=cache)


def test_bad_config_raises():
    with pytest.raises(ValueError, match="num_kv_heads: expected a divisor of num_heads=4, got 3"):
        qwen2.Qwen2Config(vocab_size=8, hidden_size=16, intermediate_size=8, num_layers=1,
                          num_heads=4, num_kv_heads=3)
    with open(os.path.join(fixture_dir("mha"), "config.json")) as f:
        config_json = json.load(f)
    with pytest.raises(ValueError, match="hidden_act: expected 'silu', got 'gelu'"):
        qwen2.Qwen2Config.from_hf({**config_json, "hidden_act": "gelu"})
    with pytest.raises(ValueError, match=r"config.json: missing Qwen2 keys \['intermediate_size'\]"):
        qwen2.Qwen2Config.from_hf({k: v for k, v in config_json.items() if k != "intermediate_size"})


def _copy_fixture(tmp_path, name: str) -> tuple[str, dict]:
    """Single-file copy of a fixture checkpoint in tmp_path, and its tensors."""
    src = fixture_dir(name)
    dst = tmp_path / name
    dst.mkdir()
    shutil.copy(os.path.join(src, "config.json"), dst / "config.json")
    tensors = dict(hf.read_safetensors(src))          # read into memory, to edit
    return str(dst), tensors


def test_missing_tensor_raises_naming_it(tmp_path):
    path, tensors = _copy_fixture(tmp_path, "gqa_untied")
    del tensors["model.layers.1.self_attn.k_proj.bias"]
    save_file(tensors, os.path.join(path, "model.safetensors"))
    expected = r"missing tensor 'model.layers.1.self_attn.k_proj.bias' \(expected shape \(32,\)\)"
    with pytest.raises(ValueError, match=expected):
        hf.load_pretrained(path)


def test_missing_untied_head_raises(tmp_path):
    path, tensors = _copy_fixture(tmp_path, "mha")
    del tensors["lm_head.weight"]
    save_file(tensors, os.path.join(path, "model.safetensors"))
    with pytest.raises(ValueError, match=r"missing tensor 'lm_head.weight'"):
        hf.load_pretrained(path)


def test_unexpected_tensor_raises_naming_it(tmp_path):
    path, tensors = _copy_fixture(tmp_path, "gqa_tied")
    tensors["model.layers.3.mlp.up_proj.weight"] = np.zeros((96, 64), np.float32)
    save_file(tensors, os.path.join(path, "model.safetensors"))
    expected = r"unexpected tensors not mapped to any parameter: model.layers.3.mlp.up_proj.weight \(96, 64\)"
    with pytest.raises(ValueError, match=expected):
        hf.load_pretrained(path)


def test_misshaped_tensor_raises_naming_it(tmp_path):
    path, tensors = _copy_fixture(tmp_path, "mha")
    tensors["model.layers.0.mlp.down_proj.weight"] = np.zeros((64, 95), np.float32)
    save_file(tensors, os.path.join(path, "model.safetensors"))
    expected = r"'model.layers.0.mlp.down_proj.weight' has shape \(95, 64\) after transpose, expected \(96, 64\)"
    with pytest.raises(ValueError, match=expected):
        hf.load_pretrained(path)


def test_tied_checkpoint_uses_embedding_as_head():
    """With tied embeddings the logits are hidden @ embedding^T (checked by hand here)."""
    module, params = load("gqa_tied")
    assert "lm_head" not in params["model"]
    ref = reference("gqa_tied")
    table = load_file(os.path.join(fixture_dir("gqa_tied"), "model.safetensors"))["model.embed_tokens.weight"]
    final_hidden = ref["hidden_states"][-1]
    np.testing.assert_allclose(final_hidden @ table.T, ref["logits"], atol=1e-4, rtol=0)
    _, hidden_states = module.apply({"params": params}, ref["input_ids"], ref["attention_mask"],
                                    return_hidden_states=True)
    ours = np.asarray(hidden_states[-1]) @ np.asarray(params["model"]["embed_tokens"]["embedding"]).T
    valid = ref["attention_mask"]
    np.testing.assert_allclose(ours[valid], ref["logits"][valid], atol=1e-4, rtol=0)


def test_sharded_on_8_device_mesh_equals_single_device():
    """data x fsdp x tensor = 2 x 2 x 2 mesh with params sharded by their logical axes."""
    module, params = load("gqa_untied")
    ref = reference("gqa_untied")
    ids = np.concatenate([ref["input_ids"], ref["input_ids"][:1]])
    mask = np.concatenate([ref["attention_mask"], ref["attention_mask"][:1]])
    single = np.asarray(module.apply({"params": params}, ids, mask))

    mesh = mesh_lib.make_mesh({"data": 2, "fsdp": 2, "tensor": 2}, devices=jax.devices()[:8])
    abstract = jax.eval_shape(module.init, jax.random.key(0), ids[:, :1])["params"]
    shardings = nn.unbox(mesh_lib.tree_shardings(mesh, abstract))
    with mesh_lib.use_mesh(mesh):
        sharded_params = jax.device_put(params, shardings)
        batch = mesh_lib.logical_sharding(mesh, ("batch", "length"))
        logits = jax.jit(lambda p, i, m: module.apply({"params": p}, i, m))(
            sharded_params, jax.device_put(ids, batch), jax.device_put(mask, batch)
        )
    q_kernel = sharded_params["model"]["layers"]["self_attn"]["q_proj"]["kernel"]
    assert q_kernel.sharding.spec == jax.sharding.PartitionSpec(None, "fsdp", "tensor", None)
    valid = mask
    np.testing.assert_allclose(np.asarray(logits)[valid], single[valid], atol=1e-5, rtol=0)


def test_bfloat16_compute_keeps_float32_params_and_logits():
    module, params = load("mha")
    ref = reference("mha")
    model = qwen2.Qwen2Model(dataclasses.replace(module.config, dtype="bfloat16"))
    variables = {"params": params["model"]}

    def run(m, ids, mask):
        out = m(m.embed(ids), mask)
        return out.last_hidden_state, m.logits(out.last_hidden_state)

    hidden, logits = jax.jit(lambda v, i, m: model.apply(v, i, m, method=run))(
        variables, ref["input_ids"], ref["attention_mask"]
    )
    assert hidden.dtype == jnp.bfloat16 and logits.dtype == jnp.float32
    valid = ref["attention_mask"]
    scale = np.abs(ref["logits"][valid]).max()
    # bfloat16 keeps ~3 significant digits; 4 layers of rounding stay within a few percent.
    assert np.abs(np.asarray(logits)[valid] - ref["logits"][valid]).max() < 0.05 * scale


def test_checkpoint_without_weights_raises(tmp_path):
    path, _ = _copy_fixture(tmp_path, "gqa_tied")
    with pytest.raises(ValueError, match=r"hf_dir: no \*\.safetensors weights in"):
        hf.load_pretrained(path)
