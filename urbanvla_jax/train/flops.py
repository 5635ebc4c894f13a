"""Model FLOPs of a training step, counted from the config (the dry run's throughput estimate).

Matmuls only, the standard accounting (PaLM / MaxText): a forward pass costs 2 FLOPs per weight
and token plus ``4 · T² · D`` per attention layer (scores and values, full ``T x T``); the
backward pass twice the forward; a decoder with ``remat="full"`` runs its forward once more.
Frozen vision encoders (they come first) run their forward only. Norms, softmax, the projector
and the heads are left out (< 1 % at 7B scale).

``ACCELERATORS``: dense bfloat16 peak FLOP/s and memory (bytes) per chip, from the vendors' data
sheets.
"""
from __future__ import annotations

from urbanvla_jax.models.qwen2 import Qwen2Config
from urbanvla_jax.models.urbanvla import UrbanVLAConfig
from urbanvla_jax.models.vit import ViTConfig

ACCELERATORS = {                       # Cloud TPU per chip; NVIDIA SXM dense (no sparsity)
    "v4": (275e12, 32e9), "v5e": (197e12, 16e9), "v5p": (459e12, 95e9), "v6e": (918e12, 32e9),
    "a100": (312e12, 80e9), "h100": (989e12, 80e9), "h200": (989e12, 141e9),
}


def decoder_forward_flops(llm: Qwen2Config, tokens: int) -> float:
    """Forward FLOPs of the Qwen2 decoder layers over one sequence of ``tokens``."""
    d, f, kv = llm.hidden_size, llm.intermediate_size, llm.num_kv_heads * llm.head_dim
    weights = 2 * d * d + 2 * d * kv + 3 * d * f            # q, o; k, v; gate, up, down
    return llm.num_layers * (2 * weights * tokens + 4 * tokens**2 * d)


def vit_forward_flops(vit: ViTConfig, image_size: tuple[int, int]) -> float:
    """Forward FLOPs of one ViT encoder on one image of ``image_size`` pixels."""
    d, p = vit.hidden_size, vit.patch_size
    patches = (image_size[0] // p) * (image_size[1] // p) + vit.num_prefix_tokens
    weights = 4 * d * d + 2 * d * vit.mlp_dim
    return 2 * 3 * p * p * d * patches + vit.num_layers * (2 * weights * patches + 4 * patches**2 * d)


def train_flops_per_sample(model: UrbanVLAConfig, tokens: int, vision_frozen: bool) -> float:
    """Model FLOPs of one navigation sample (``tokens`` decoder tokens, every frame and camera) in
    a training step."""
    decoder = decoder_forward_flops(model.llm, tokens) * (3 + (model.llm.remat == "full"))
    v = model.vision
    images = model.max_frames * model.num_cameras
    encoders = images * (vit_forward_flops(v.dinov2, v.dinov2_image_size)
                         + vit_forward_flops(v.siglip, v.siglip_image_size))
    return decoder + encoders * (1 if vision_frozen else 3)


def accelerator(name: str) -> tuple[float, float]:
    """(peak bfloat16 FLOP/s, memory bytes) of one chip of ``name``; ``ValueError`` listing the known ones."""
    if name not in ACCELERATORS:
        raise ValueError(f"accelerator: expected one of {sorted(ACCELERATORS)}, got {name!r}")
    return ACCELERATORS[name]


def step_estimate(flops_per_step: float, batch: int, tokens: int, devices: int, accelerator_name: str,
                  mfu: float) -> dict:
    """Step time (s), samples/s and decoder tokens/s of a step of ``batch`` samples on ``devices``
    chips of ``accelerator_name`` running at model FLOP utilisation ``mfu``."""
    if not 0 < mfu <= 1:
        raise ValueError(f"mfu: expected in (0, 1], got {mfu}")
    step_s = flops_per_step / (mfu * accelerator(accelerator_name)[0] * devices)
    return {"accelerator": accelerator_name, "mfu": mfu, "step_s": step_s, "samples_per_s": batch / step_s,
            "tokens_per_s": batch * tokens / step_s}


def decoder_activation_bytes(llm: Qwen2Config, tokens: int, batch: int) -> int:
    """Bytes of the decoder's activations held by one device for ``batch`` sequences of
    ``tokens`` during the backward pass.

    ``remat="full"`` keeps each layer's input (``B·T·D`` in the compute dtype) and rebuilds one
    layer at a time: its working set is the float32 attention scores (``B·H·T²``) and the MLP's
    gate, up and product (``3·B·T·F``) besides a few ``B·T·D`` tensors. Without remat every layer
    keeps that working set.
    """
    itemsize = 2 if llm.dtype == "bfloat16" else 4
    bt = batch * tokens
    layer = (4 * batch * llm.num_heads * tokens**2
             + itemsize * (3 * bt * llm.intermediate_size + 6 * bt * llm.hidden_size))
    if llm.remat == "full":
        return llm.num_layers * itemsize * bt * llm.hidden_size + layer
    return llm.num_layers * layer
