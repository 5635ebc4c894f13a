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
from urbanvla_jax.train import loop, sft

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
    tokenizer, chat_format = sft.text_setup(config)
    assert chat_format == "chatml"
    model = sft.model_config(config)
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
