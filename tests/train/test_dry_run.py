"""--dry-run numbers for navfom7b on an 8-device fsdp mesh, against hand computations."""
import pytest

from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, sft


def _qwen2_7b_params() -> int:
    # Qwen2-7B: V=152064, D=3584, I=18944, 28 layers, 28 query / 4 kv heads of 128, untied head.
    v, d, i, layers, kv = 152064, 3584, 18944, 28, 4 * 128
    attention = (d * d + d) + 2 * (d * kv + kv) + d * d      # q, k, v with bias; o without
    mlp = 3 * d * i                                           # gate, up, down
    norms = 2 * d
    return 2 * v * d + layers * (attention + mlp + norms) + d


@pytest.fixture(scope="module")
def report():
    config = config_lib.load_config("sft.py:navfom7b")
    return loop.describe(sft.make_task(config), config, num_devices=8)


def test_llm_count_matches_qwen2_7b(report):
    assert _qwen2_7b_params() == 7_615_616_512          # the published count of Qwen2-7B
    assert report["params_per_module"]["llm"] == _qwen2_7b_params()


def test_vision_encoders_frozen(report):
    # DINOv2-L/14 (~304 M) + SigLIP-so400m/14 vision tower (~413 M), frozen; Q/V heads frozen in SFT.
    encoders = report["params_per_module"]["visual/encoder"]
    assert 0.99 * (304e6 + 413e6) < encoders < 1.01 * (304e6 + 413e6)
    frozen = encoders + report["params_per_module"]["q_head"] + report["params_per_module"]["v_head"]
    assert report["params_frozen"] == frozen
    assert report["params_trainable"] == report["params_total"] - frozen


def test_state_fits_80gb_on_8_fsdp_devices(report):
    assert report["mesh"] == {"data": 1, "fsdp": 8, "tensor": 1}
    total, trainable = report["params_total"], report["params_trainable"]
    # float32 params + two float32 Adam moments of the trainable ones, split 8 ways.
    hand_params = 4 * total / 8
    hand_optimizer = 2 * 4 * trainable / 8
    assert report["param_bytes_per_device"] == pytest.approx(hand_params, rel=0.02)
    assert report["optimizer_bytes_per_device"] == pytest.approx(hand_optimizer, rel=0.02)
    assert report["state_bytes_per_device"] < 80e9
    assert report["state_bytes_per_device"] == pytest.approx(hand_params + hand_optimizer, rel=0.02)


def test_tokens_per_sample(report):
    # 8 frames x 4 cameras: 7 history frames of 1 + 2x2 tokens, the newest of 1 + 8x8; 256 text; 1 action.
    assert report["tokens_per_sample"] == 4 * (7 * 5 + 65) + 256 + 1


def test_formatted_report_says_it_fits(report):
    text = loop.format_description(report)
    assert "fits an 80 GB accelerator" in text and "trainable params" in text


def test_pod_shapes_report_flops_throughput_and_memory_with_activations(capsys):
    from urbanvla_jax.train import __main__ as train_main

    argv = ["--config", "configs/sft.py:navfom7b", "--dry-run", "--devices", "64", "--config.mesh.fsdp=64",
            "--accelerator", "v5p"]
    assert train_main.main(argv) == 0
    out = capsys.readouterr().out
    flops = float(out.split("model FLOPs per step: ")[1].split()[0])
    # Published sizes: Qwen2-7B has 6.53 B non-embedding params (8 FLOPs per param and token with
    # full remat: forward, backward, forward again), DINOv2-L 304 M and SigLIP-so400m 413 M (forward
    # only: frozen) over 577 / 576 patches of 32 images; attention adds a few per cent.
    hand = 256 * (8 * 6.53e9 * 657 + 32 * 2 * (304e6 * 577 + 413e6 * 576))
    assert 1.0 < flops / hand < 1.06, (flops, hand)
    step_s = float(out.split("at MFU 0.40: ")[1].split(" s per step")[0])
    assert step_s == pytest.approx(flops / (0.4 * 459e12 * 64), rel=0.01)        # v5p: 459 TFLOP/s bf16
    assert "per device with activations: +" in out and "fits an 95 GB accelerator" in out
    assert train_main.main([*argv[:-2], "--accelerator", "h100", "--mfu", "0.5"]) == 0
    assert "on 64 x h100 at MFU 0.50" in capsys.readouterr().out


def test_a_mesh_that_does_not_divide_the_model_is_named(capsys):
    from urbanvla_jax.train import __main__ as train_main

    with pytest.raises(SystemExit):
        train_main.main(["--config", "configs/sft.py:navfom7b", "--dry-run", "--devices", "256",
                         "--config.mesh.fsdp=256"])
    assert "param visual/encoder/siglip/embeddings/position_embeddings of shape (729, 1152) does not split" in \
        capsys.readouterr().err
