"""A run initialised from pretrained Hugging Face checkpoints (``config.init``), against
transformers' own outputs (``tests/fixtures/make_pretrained_fixtures.py``): LM logits, vision
features, the tokenizer and its chat format; mismatched checkpoints; the 7B dry run."""
import json
import logging
import math
import os
import shutil

import jax
import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from urbanvla_jax import export as export_cli
from urbanvla_jax.models import converted, presets
from urbanvla_jax.models.qwen2 import Qwen2ForCausalLM
from urbanvla_jax.models.vit import ViT
from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.policy.bundle import load_bundle
from urbanvla_jax.policy.checkpoint import read_record, restore
from urbanvla_jax.text import chat
from urbanvla_jax.text.tokenizer import Tokenizer
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, recipe, sft

FIXTURES = os.path.join(os.path.dirname(__file__), os.pardir, "fixtures", "pretrained_tiny")
PARTS = ("qwen2", "dinov2", "siglip")


def fixture(part: str) -> str:
    return os.path.abspath(os.path.join(FIXTURES, part))


def reference(part: str):
    return np.load(os.path.join(fixture(part), "reference.npz"))


def tiny_config(**init):
    config = config_lib.load_config("configs/sft.py:tiny")
    overrides = [(f"init.{k}", v) for k, v in init.items()] + [("eval.at_end", "False"), ("steps", "3"),
                                                                ("checkpoint_every", "3")]
    config_lib.apply_overrides(config, overrides)
    return config


ALL = {"llm": fixture("qwen2"), "dinov2": fixture("dinov2"), "siglip": fixture("siglip")}


@pytest.fixture(scope="module")
def initialised():
    """(config, task, fresh params as numpy, params after the warm start) on one device."""
    config = tiny_config(**ALL)
    task = sft.make_task(config, make_data=None)
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    with mesh_lib.use_mesh(mesh):
        init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
        fresh = init(jax.random.key(config.seed)).params
        fresh_host = jax.tree.map(np.asarray, fresh)
        warm = task.warm_start(fresh, mesh)
    return config, task, fresh_host, jax.tree.map(np.asarray, warm)


def test_the_language_model_gives_transformers_logits(initialised):
    _, _, _, warm = initialised
    ref = reference("qwen2")
    module = Qwen2ForCausalLM(presets.tiny().llm)
    logits = module.apply({"params": {"model": warm["llm"]}}, ref["chat_ids"])
    np.testing.assert_allclose(np.asarray(logits)[:, ref["logit_positions"]], ref["logits"], atol=1e-4, rtol=0)


@pytest.mark.parametrize("part", ["dinov2", "siglip"])
def test_the_vision_encoders_give_transformers_features(initialised, part):
    _, _, _, warm = initialised
    ref = reference(part)
    encoder = ViT(getattr(presets.tiny().vision, part))
    features = encoder.apply({"params": warm["visual"]["encoder"][part]}, ref["pixel_values"])
    np.testing.assert_allclose(np.asarray(features), ref["last_hidden_state"], atol=1e-4, rtol=0)


def test_everything_else_keeps_its_fresh_initialisation(initialised):
    _, _, fresh, warm = initialised
    for name in ("action_query", "action_head", "q_head", "v_head", "roadbook_token"):
        assert jax.tree.all(jax.tree.map(np.array_equal, warm[name], fresh[name])), name
    for name in ("projector", "indicator"):
        assert jax.tree.all(jax.tree.map(np.array_equal, warm["visual"][name], fresh["visual"][name])), name
    assert not np.array_equal(warm["llm"]["embed_tokens"]["embedding"], fresh["llm"]["embed_tokens"]["embedding"])


def test_the_tokenizer_and_chat_format_are_the_llms(initialised):
    config, _, _, _ = initialised
    ref = reference("qwen2")
    tokenizer, chat_format = recipe.text_setup(config)
    assert chat_format == "chatml"
    model = recipe.model_config(config)
    instruction = str(ref["instruction"])
    ids = tokenizer.encode(instruction)
    assert tokenizer.decode(ids) == instruction
    # transformers' apply_chat_template of one user turn == our prefix + instruction + suffix
    ours = list(model.text_prefix) + tokenizer.encode(instruction + chat.get("chatml").suffix)
    assert ours == ref["chat_ids"][0].tolist()
    hf_tokenizer = Tokenizer.from_file(os.path.join(fixture("qwen2"), "tokenizer.json"))
    assert ids == hf_tokenizer.encode(instruction)


def test_a_run_trains_from_the_checkpoints_and_carries_the_tokenizer(initialised, tmp_path, caplog,
                                                                     make_synthetic_data):
    config, _, fresh, warm = initialised
    task = sft.make_task(config, make_data=make_synthetic_data("tiny", 3, 1))
    with caplog.at_level(logging.WARNING):
        result = loop.train(config, tmp_path / "run", task, progress=False, devices=jax.devices()[:1])
    log = caplog.text
    for key, path in ALL.items():
        assert f"init.{key} = {path}" in log
    assert "freshly initialised" in log and "head (SigLIP's MAP pooling head)" in log
    rows = loop.read_metrics(tmp_path / "run")
    assert [r["step"] for r in rows] == [1, 2, 3] and all(math.isfinite(r["loss"]) for r in rows)
    assert result["step"] == 3
    record, step = read_record(tmp_path / "run")
    assert step == 3 and record.inputs.chat_format == "chatml"
    ref = reference("qwen2")
    instruction = str(ref["instruction"])
    assert record.tokenizer().encode(instruction) == Tokenizer.from_file(
        os.path.join(fixture("qwen2"), "tokenizer.json")).encode(instruction)

    _, params, _ = restore(tmp_path / "run")
    params = jax.tree.map(np.asarray, params)
    for name in ("action_query", "action_head"):
        moved = max(float(np.max(np.abs(a - b))) for a, b in
                    zip(jax.tree.leaves(params[name]), jax.tree.leaves(fresh[name])))
        assert moved > 1e-4, name
    # the backbone started from the checkpoints, not from random values
    start = warm["llm"]["embed_tokens"]["embedding"]
    assert np.max(np.abs(params["llm"]["embed_tokens"]["embedding"] - start)) < 0.1 * np.max(np.abs(start))

    bundle = tmp_path / "bundle"
    export_cli.main(["--workdir", str(tmp_path / "run"), "--out", str(bundle)])
    assert Tokenizer.from_file(bundle / "tokenizer.json").encode(instruction) == record.tokenizer().encode(instruction)
    assert load_bundle(bundle).spec.chat_format == "chatml"


# ----------------------------------------------------------------------------- mismatches


def _copy(tmp_path, part: str, edit_tensors=None, edit_config=None) -> str:
    out = tmp_path / part
    shutil.copytree(fixture(part), out)
    if edit_tensors is not None:
        tensors = edit_tensors(load_file(str(out / "model.safetensors")))
        save_file(tensors, str(out / "model.safetensors"))
    if edit_config is not None:
        config = json.loads((out / "config.json").read_text())
        edit_config(config)
        (out / "config.json").write_text(json.dumps(config))
    return str(out)


def _fewer_layers(tensors):
    return {k: v for k, v in tensors.items() if ".layers.1." not in k}


def _wider(tensors):
    # a Qwen2 of hidden size 96 (4 heads of 24, 2 kv heads) and MLP 192: every tensor re-shaped
    def shape(name, old):
        if "k_proj" in name or "v_proj" in name:
            return (48, 96) if name.endswith("weight") else (48,)
        if "gate_proj" in name or "up_proj" in name:
            return (192, 96)
        if "down_proj" in name:
            return (96, 192)
        return tuple(96 if n == 64 else n for n in old)
    return {k: np.zeros(shape(k, v.shape), v.dtype) for k, v in tensors.items()}


def _other_vocab(tensors):
    return {k: (v[:1024] if k == "model.embed_tokens.weight" else v) for k, v in tensors.items()}


@pytest.mark.parametrize("edit_tensors,edit_config,message", [
    (_fewer_layers, lambda c: c.update(num_hidden_layers=1),
     r"init.llm: tensor model.layers.0.input_layernorm.weight -> param llm/layers/input_layernorm/scale: "
     r"the checkpoint's shape is \(1, 64\), the preset needs \(2, 64\) \(layers stacked"),
    (_wider, lambda c: c.update(hidden_size=96, intermediate_size=192),
     r"init.llm: tensor model.embed_tokens.weight -> param llm/embed_tokens/embedding: the checkpoint's "
     r"shape is \(2048, 96\), the preset needs \(2048, 64\)"),
    (_other_vocab, lambda c: c.update(vocab_size=1024),
     r"tensor model.embed_tokens.weight -> param llm/embed_tokens/embedding: the checkpoint's shape is "
     r"\(1024, 64\), the preset needs \(2048, 64\)"),
    (None, lambda c: c.update(rms_norm_eps=1e-5), r"init.llm: the checkpoint's rms_norm_eps is 1e-05, the preset's "
     r"llm.rms_norm_eps is 1e-06"),
])
def test_a_checkpoint_that_does_not_fit_fails_before_compute(tmp_path, edit_tensors, edit_config, message):
    path = _copy(tmp_path, "qwen2", edit_tensors, edit_config)
    with pytest.raises(ValueError, match=message):
        sft.make_task(tiny_config(llm=path))


def test_vision_mismatches_name_the_tensor(tmp_path):
    # another patch size: DINOv2 with patch 4 on the tiny preset's patch 8
    path = _copy(tmp_path, "dinov2", edit_config=lambda c: c.update(patch_size=4, image_size=16),
                 edit_tensors=lambda t: {k: (v[:, :, :4, :4] if k.endswith("projection.weight") else v)
                                         for k, v in t.items()})
    with pytest.raises(ValueError, match=r"init.dinov2: tensor embeddings.patch_embeddings.projection.weight -> "
                                         r"param visual/encoder/dinov2/embeddings/projection/kernel"):
        sft.make_task(tiny_config(dinov2=path))
    with pytest.raises(ValueError, match="init.siglip: expected a siglip checkpoint, got ViT \\(dinov2\\)"):
        sft.make_task(tiny_config(siglip=fixture("dinov2")))
    without_tokenizer = _copy(tmp_path, "qwen2")
    os.remove(os.path.join(without_tokenizer, "tokenizer.json"))
    with pytest.raises(ValueError, match="init.llm: no tokenizer.json"):
        sft.make_task(tiny_config(llm=without_tokenizer))
    with pytest.raises(ValueError, match="init.llm: '/nonexistent/qwen2' is not a directory"):
        sft.make_task(tiny_config(llm="/nonexistent/qwen2"))
    with pytest.raises(ValueError, match="init.dinov2: '/nonexistent/dinov2' is not a directory"):
        sft.make_task(tiny_config(dinov2="/nonexistent/dinov2"))


def test_a_converted_checkpoint_initialises_like_its_hf_directory(tmp_path, initialised):
    import importlib.util

    _, _, _, warm = initialised
    path = os.path.join(os.path.dirname(__file__), os.pardir, os.pardir, "third_party_weights", "convert.py")
    spec = importlib.util.spec_from_file_location("convert_weights", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    script.convert(fixture("siglip"), str(tmp_path / "siglip"))
    script.convert(fixture("qwen2"), str(tmp_path / "qwen2"))
    assert converted.is_converted(str(tmp_path / "qwen2")) and (tmp_path / "qwen2" / "tokenizer.json").is_file()
    config = tiny_config(llm=str(tmp_path / "qwen2"), siglip=str(tmp_path / "siglip"))
    task = sft.make_task(config)
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
    params = jax.tree.map(np.asarray, task.warm_start(init(jax.random.key(config.seed)).params, mesh))
    for got, want in ((params["llm"], warm["llm"]), (params["visual"]["encoder"]["siglip"],
                                                     warm["visual"]["encoder"]["siglip"])):
        assert jax.tree.all(jax.tree.map(np.array_equal, got, want))


# ----------------------------------------------------------------------------- the 7B dry run


def write_abstract_checkpoint(root, config_json: dict, tensors: dict) -> None:
    """config.json and a sparse model.safetensors: a real header (bfloat16 tensors of the given
    shapes), the data region left as a hole, so the file has its full size but no content."""
    root.mkdir()
    (root / "config.json").write_text(json.dumps(config_json))
    header, offset = {}, 0
    for name, shape in tensors.items():
        size = 2 * math.prod(shape)
        header[name] = {"dtype": "BF16", "shape": list(shape), "data_offsets": [offset, offset + size]}
        offset += size
    blob = json.dumps(header).encode()
    blob += b" " * (-len(blob) % 8)
    with open(root / "model.safetensors", "wb") as f:
        f.write(len(blob).to_bytes(8, "little") + blob)
        f.truncate(8 + len(blob) + offset)


def qwen2_7b_tensors() -> dict:
    v, d, f, kv = 152064, 3584, 18944, 4 * 128
    tensors = {"model.embed_tokens.weight": (v, d)}
    for i in range(28):
        p = f"model.layers.{i}."
        tensors.update({p + "input_layernorm.weight": (d,), p + "post_attention_layernorm.weight": (d,),
                        p + "self_attn.q_proj.weight": (d, d), p + "self_attn.q_proj.bias": (d,),
                        p + "self_attn.k_proj.weight": (kv, d), p + "self_attn.k_proj.bias": (kv,),
                        p + "self_attn.v_proj.weight": (kv, d), p + "self_attn.v_proj.bias": (kv,),
                        p + "self_attn.o_proj.weight": (d, d), p + "mlp.gate_proj.weight": (f, d),
                        p + "mlp.up_proj.weight": (f, d), p + "mlp.down_proj.weight": (d, f)})
    tensors.update({"model.norm.weight": (d,), "lm_head.weight": (v, d)})
    return tensors


def dinov2_large_tensors() -> dict:
    d = 1024
    tensors = {"embeddings.cls_token": (1, 1, d), "embeddings.mask_token": (1, d),
               "embeddings.position_embeddings": (1, 1 + 37 * 37, d),
               "embeddings.patch_embeddings.projection.weight": (d, 3, 14, 14),
               "embeddings.patch_embeddings.projection.bias": (d,)}
    for i in range(24):
        p = f"encoder.layer.{i}."
        for name in ("norm1", "norm2"):
            tensors.update({p + name + ".weight": (d,), p + name + ".bias": (d,)})
        for name in ("attention.attention.query", "attention.attention.key", "attention.attention.value",
                     "attention.output.dense"):
            tensors.update({p + name + ".weight": (d, d), p + name + ".bias": (d,)})
        tensors.update({p + "layer_scale1.lambda1": (d,), p + "layer_scale2.lambda1": (d,),
                        p + "mlp.fc1.weight": (4 * d, d), p + "mlp.fc1.bias": (4 * d,),
                        p + "mlp.fc2.weight": (d, 4 * d), p + "mlp.fc2.bias": (d,)})
    tensors.update({"layernorm.weight": (d,), "layernorm.bias": (d,)})
    return tensors


def siglip_so400m_tensors() -> dict:
    d, f, p0 = 1152, 4304, "vision_model."
    tensors = {p0 + "embeddings.patch_embedding.weight": (d, 3, 14, 14), p0 + "embeddings.patch_embedding.bias": (d,),
               p0 + "embeddings.position_embedding.weight": (27 * 27, d)}
    for i in range(27):
        p = f"{p0}encoder.layers.{i}."
        for name in ("layer_norm1", "layer_norm2"):
            tensors.update({p + name + ".weight": (d,), p + name + ".bias": (d,)})
        for name in ("q_proj", "k_proj", "v_proj", "out_proj"):
            tensors.update({p + f"self_attn.{name}.weight": (d, d), p + f"self_attn.{name}.bias": (d,)})
        tensors.update({p + "mlp.fc1.weight": (f, d), p + "mlp.fc1.bias": (f,), p + "mlp.fc2.weight": (d, f),
                        p + "mlp.fc2.bias": (d,)})
    tensors.update({p0 + "post_layernorm.weight": (d,), p0 + "post_layernorm.bias": (d,)})
    head = {"head.probe": (1, 1, d), "head.attention.in_proj_weight": (3 * d, d),
            "head.attention.in_proj_bias": (3 * d,), "head.attention.out_proj.weight": (d, d),
            "head.attention.out_proj.bias": (d,),
            "head.layernorm.weight": (d,), "head.layernorm.bias": (d,), "head.mlp.fc1.weight": (f, d),
            "head.mlp.fc1.bias": (f,), "head.mlp.fc2.weight": (d, f), "head.mlp.fc2.bias": (d,)}
    tensors.update({p0 + k: v for k, v in head.items()})
    return tensors


QWEN2_7B = {"architectures": ["Qwen2ForCausalLM"], "model_type": "qwen2", "vocab_size": 152064, "hidden_size": 3584,
            "intermediate_size": 18944, "num_hidden_layers": 28, "num_attention_heads": 28, "num_key_value_heads": 4,
            "rope_theta": 1000000.0, "rms_norm_eps": 1e-6, "tie_word_embeddings": False,
            "max_position_embeddings": 131072, "hidden_act": "silu"}
DINOV2_LARGE = {"architectures": ["Dinov2Model"], "model_type": "dinov2", "hidden_size": 1024, "num_hidden_layers": 24,
                "num_attention_heads": 16, "mlp_ratio": 4, "patch_size": 14, "image_size": 518, "hidden_act": "gelu",
                "layerscale_value": 1.0, "layer_norm_eps": 1e-6}
SIGLIP_SO400M = {"architectures": ["SiglipVisionModel"], "model_type": "siglip_vision_model", "hidden_size": 1152,
                 "image_size": 384, "intermediate_size": 4304, "num_attention_heads": 16, "num_hidden_layers": 27,
                 "patch_size": 14}


def test_navfom7b_dry_run_reports_what_would_be_loaded(tmp_path, capsys):
    from urbanvla_jax.train import __main__ as train_main

    parts = {"llm": (QWEN2_7B, qwen2_7b_tensors()), "dinov2": (DINOV2_LARGE, dinov2_large_tensors()),
             "siglip": (SIGLIP_SO400M, siglip_so400m_tensors())}
    for key, (config_json, tensors) in parts.items():
        write_abstract_checkpoint(tmp_path / key, config_json, tensors)
    shutil.copyfile(os.path.join(fixture("qwen2"), "tokenizer.json"), tmp_path / "llm" / "tokenizer.json")
    assert os.stat(tmp_path / "llm" / "model.safetensors").st_blocks * 512 < 1e6    # 15 GB, all hole

    args = [f"--config.init.{key}={tmp_path / key}" for key in parts]
    assert train_main.main(["--config", "configs/sft.py:navfom7b", "--dry-run", "--devices", "8", *args]) == 0
    out = capsys.readouterr().out
    # hand count of what is read: every tensor but DINOv2's mask token and SigLIP's MAP head; 15 params of
    # Qwen2 (embedding, head, final norm, 12 stacked layer leaves), 24 of DINOv2 (4 embedding, 18 layer, 2 norm)
    values = {key: sum(math.prod(s) for name, s in tensors.items()
                       if name != "embeddings.mask_token" and ".head." not in name)
              for key, (_, tensors) in parts.items()}
    assert f"init.llm = {tmp_path / 'llm'} (Hugging Face Qwen2ForCausalLM): 15 params, {values['llm']:,} values" in out
    assert f"init.dinov2 = {tmp_path / 'dinov2'} (Hugging Face ViT): 24 params, {values['dinov2']:,} values" in out
    assert "not used (no place in the model): head (SigLIP's MAP pooling head)" in out
    # float32 params on 8-way fsdp
    assert f"per device: {4 * sum(values.values()) / 8 / 2**30:.2f} GiB of the params are read from these" in out
    assert "fits an 80 GB accelerator" in out


def test_a_resume_whose_tokenizer_file_changed_is_refused(tmp_path, save_run):
    import tokenizers

    llm = _copy(tmp_path, "qwen2")
    config = tiny_config(llm=llm)
    save_run(tmp_path / "run", config, sft.make_task(config, make_data=lambda: None), rng_seed=0)
    changed = tokenizers.Tokenizer.from_file(os.path.join(llm, "tokenizer.json"))
    changed.add_tokens(["sidewalk"])
    changed.save(os.path.join(llm, "tokenizer.json"))
    refused = r"checkpoint 2 trained another policy \(different: tokenizer\); a file the run read"
    with pytest.raises(ValueError, match=refused):
        loop.train(config, tmp_path / "run", sft.make_task(config, make_data=lambda: None), progress=False,
                   devices=jax.devices()[:1])


def test_loading_places_each_param_onto_its_shards_holding_one_param_on_the_host(tmp_path):
    import tracemalloc

    import flax.linen as nn

    from urbanvla_jax.models.urbanvla import UrbanVLA, init_params
    from urbanvla_jax.train import pretrained

    if jax.device_count() < 8:
        pytest.skip("needs the 8 host devices of tests/conftest.py")
    # an HF Qwen2 of the small preset's LLM: width 256, MLP 768, 4 layers, 4 / 2 heads, vocab 2048, tied
    d, f, layers, kv, vocab = 256, 768, 4, 128, 2048
    rng = np.random.default_rng(0)
    tensors = {"model.embed_tokens.weight": rng.standard_normal((vocab, d), np.float32),
               "model.norm.weight": rng.standard_normal(d, np.float32)}
    for i in range(layers):
        p = f"model.layers.{i}."
        for name, rows in (("q_proj", d), ("k_proj", kv), ("v_proj", kv)):
            tensors[f"{p}self_attn.{name}.weight"] = rng.standard_normal((rows, d), np.float32)
            tensors[f"{p}self_attn.{name}.bias"] = rng.standard_normal(rows, np.float32)
        tensors[f"{p}self_attn.o_proj.weight"] = rng.standard_normal((d, d), np.float32)
        for name, shape in (("gate_proj", (f, d)), ("up_proj", (f, d)), ("down_proj", (d, f))):
            tensors[f"{p}mlp.{name}.weight"] = rng.standard_normal(shape, np.float32)
        for name in ("input_layernorm", "post_attention_layernorm"):
            tensors[f"{p}{name}.weight"] = rng.standard_normal(d, np.float32)
    with open(os.path.join(fixture("qwen2"), "config.json")) as file:
        config = json.load(file)
    config.update(hidden_size=d, intermediate_size=f, num_hidden_layers=layers, layer_types=["full_attention"] * layers)
    (tmp_path / "llm").mkdir()
    (tmp_path / "llm" / "config.json").write_text(json.dumps(config))
    save_file(tensors, str(tmp_path / "llm" / "model.safetensors"))
    weights = sum(t.nbytes for t in tensors.values())
    largest = 4 * layers * d * f                       # a stacked MLP kernel

    model = presets.small()
    boxed = jax.eval_shape(lambda k: init_params(UrbanVLA(model), k), jax.random.key(0))
    mesh = mesh_lib.make_mesh({"data": 1, "fsdp": 8, "tensor": 1})
    shardings = nn.unbox(mesh_lib.tree_shardings(mesh, boxed))
    fresh = jax.tree.map(lambda a, s: jax.device_put(np.zeros(a.shape, a.dtype), s), nn.unbox(boxed), shardings)
    plan = pretrained.plan(model, {"llm": str(tmp_path / "llm")}, pretrained.describe_paths(fresh))
    tracemalloc.start()
    params = plan.apply(fresh)
    host_peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()

    llm = params["llm"]
    # one copy on the devices: the kernels and the embedding split over the 8 fsdp shards (only
    # the norm scales and biases, 4,352 values, are replicated by their sharding rules)
    device_bytes = sum(s.data.nbytes for x in jax.tree.leaves(llm) for s in x.addressable_shards)
    assert device_bytes == weights + 7 * 4 * (d + 2 * layers * d + layers * (d + 2 * kv))
    assert jax.tree.all(jax.tree.map(lambda x, s: x.sharding == s, llm, shardings["llm"]))
    assert llm["layers"]["mlp"]["up_proj"]["kernel"].addressable_shards[0].data.shape == (layers, d // 8, f)
    np.testing.assert_array_equal(np.asarray(llm["embed_tokens"]["embedding"]), tensors["model.embed_tokens.weight"])
    np.testing.assert_array_equal(np.asarray(llm["layers"]["mlp"]["down_proj"]["kernel"][2]),
                                  tensors["model.layers.2.mlp.down_proj.weight"].T)
    # the host holds one param at a time (here also its shards, CPU devices being host memory),
    # never the whole model: measured 1.73x the largest param, 0.37x the weights
    assert host_peak < 2 * largest < 0.5 * weights, (host_peak, largest, weights)


def test_init_urbanvla_takes_all_params_and_the_tokenizer_of_another_run(tmp_path, save_run, initialised):
    source_config = tiny_config(llm=fixture("qwen2"))
    saved = save_run(tmp_path / "a", source_config, sft.make_task(source_config, make_data=lambda: None), rng_seed=7)
    config = tiny_config(urbanvla=str(tmp_path / "a"))
    assert recipe.text_setup(config)[1] == "chatml"
    assert recipe.policy_record(config, recipe.model_config(config)) == read_record(tmp_path / "a")[0]
    task = sft.make_task(config, make_data=lambda: None)
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
    warm = task.warm_start(init(jax.random.key(config.seed)).params, mesh)
    assert jax.tree.all(jax.tree.map(np.array_equal, jax.tree.map(np.asarray, warm),
                                     jax.tree.map(np.asarray, saved.params)))
    # another preset's run does not fit: the first tensor that differs is named with both shapes
    small = config_lib.load_config("configs/sft.py:small")
    config_lib.apply_overrides(small, [("init.urbanvla", str(tmp_path / "a"))])
    with pytest.raises(ValueError, match=r"init.urbanvla: tensor params/\S+ -> param \S+: the checkpoint's shape is "):
        sft.make_task(small)
