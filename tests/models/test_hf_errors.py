"""Bad Hugging Face checkpoint directories: one error naming the file (and key) at fault."""
import json
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from urbanvla_jax.models import hf

FIXTURE = Path(__file__).resolve().parents[1] / "fixtures" / "qwen2_mha"


@pytest.fixture
def checkpoint(tmp_path):
    target = tmp_path / "qwen2"
    shutil.copytree(FIXTURE, target)
    return target


def test_malformed_config_json_names_the_file(checkpoint):
    (checkpoint / "config.json").write_text('{"architectures": ["Qwen2ForCausalLM"], ')
    with pytest.raises(ValueError, match=r"qwen2/config.json: config.json is not valid JSON"):
        hf.load_pretrained(str(checkpoint))


def test_a_zero_size_names_the_key(checkpoint):
    config = json.loads((checkpoint / "config.json").read_text())
    (checkpoint / "config.json").write_text(json.dumps({**config, "num_attention_heads": 0}))
    with pytest.raises(ValueError, match=r"config.json: num_attention_heads must be an integer >= 1, got 0"):
        hf.load_pretrained(str(checkpoint))


def test_an_index_without_weight_map_names_the_index(checkpoint):
    (checkpoint / "model.safetensors.index.json").write_text('{"metadata": {}}')
    with pytest.raises(ValueError, match=r"model.safetensors.index.json: expected a 'weight_map' object"):
        hf.load_pretrained(str(checkpoint))


def test_a_truncated_safetensors_file_names_it(checkpoint):
    data = (checkpoint / "model.safetensors").read_bytes()
    (checkpoint / "model.safetensors").write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=r"model.safetensors: not a readable safetensors file"):
        hf.load_pretrained(str(checkpoint))


def test_loading_peaks_near_the_weights_not_twice_them(tmp_path):
    import tracemalloc

    from safetensors.numpy import save_file

    d, f, layers, heads, kv, vocab = 256, 1024, 8, 4, 2, 512
    dh = d // heads
    config = json.loads((FIXTURE / "config.json").read_text())
    config.update(hidden_size=d, intermediate_size=f, num_hidden_layers=layers, num_attention_heads=heads,
                  num_key_value_heads=kv, vocab_size=vocab, layer_types=["full_attention"] * layers,
                  tie_word_embeddings=True)
    rng = np.random.default_rng(0)
    tensors = {"model.embed_tokens.weight": rng.standard_normal((vocab, d), np.float32),
               "model.norm.weight": np.ones(d, np.float32)}
    for i in range(layers):
        p = f"model.layers.{i}."
        for name, rows in (("q_proj", heads * dh), ("k_proj", kv * dh), ("v_proj", kv * dh)):
            tensors[f"{p}self_attn.{name}.weight"] = rng.standard_normal((rows, d), np.float32)
            tensors[f"{p}self_attn.{name}.bias"] = np.zeros(rows, np.float32)
        tensors[f"{p}self_attn.o_proj.weight"] = rng.standard_normal((d, heads * dh), np.float32)
        tensors[f"{p}mlp.gate_proj.weight"] = rng.standard_normal((f, d), np.float32)
        tensors[f"{p}mlp.up_proj.weight"] = rng.standard_normal((f, d), np.float32)
        tensors[f"{p}mlp.down_proj.weight"] = rng.standard_normal((d, f), np.float32)
        tensors[f"{p}input_layernorm.weight"] = np.ones(d, np.float32)
        tensors[f"{p}post_attention_layernorm.weight"] = np.ones(d, np.float32)
    root = tmp_path / "wide"
    root.mkdir()
    (root / "config.json").write_text(json.dumps(config))
    save_file(tensors, str(root / "model.safetensors"))
    weights = sum(t.nbytes for t in tensors.values())
    del tensors
    tracemalloc.start()
    _, params = hf.load_pretrained(str(root))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert sum(np.asarray(x).nbytes for x in __import__("jax").tree.leaves(params)) == weights
    assert peak < 1.5 * weights, (peak, weights)


def test_reading_a_checkpoint_touches_no_tensor_data_until_materialized(monkeypatch):
    reads = []
    original = hf.ShardedTensors.__getitem__
    monkeypatch.setattr(hf.ShardedTensors, "__getitem__", lambda self, name: reads.append(name) or original(self, name))
    module, lazy = hf.read_pretrained(str(FIXTURE))
    assert reads == []                                  # names and shapes come from the headers
    leaves = jax.tree.leaves(lazy, is_leaf=hf.is_lazy)
    assert all(isinstance(x, hf.LazyTensor) for x in leaves)
    params = hf.materialize(lazy)
    assert len(reads) == len(set(reads)) == len(hf.read_safetensors(str(FIXTURE)))   # each tensor read once
    _, eager = hf.load_pretrained(str(FIXTURE))
    assert jax.tree.all(jax.tree.map(np.array_equal, params, eager))
