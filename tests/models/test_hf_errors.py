"""Bad Hugging Face checkpoint directories: one error naming the file (and key) at fault."""
import json
import shutil
from pathlib import Path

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
