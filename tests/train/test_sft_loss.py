"""SFT loss terms against hand computations."""
import math

import jax.numpy as jnp
import numpy as np
import pytest

from urbanvla_jax.train import recipe, sft


def test_answer_cross_entropy_masks_the_prompt():
    # Vocabulary of 3; logits at position l predict token l + 1.
    logits = jnp.asarray([[[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [5.0, 5.0, 5.0]]], jnp.float32)
    tokens = jnp.asarray([[1, 2, 0, 1]], jnp.int32)
    loss_mask = jnp.asarray([[False, False, True, True]])   # answer = tokens 2 and 3
    # Targets: token 0 at l=2 (predicted by logits[1]), token 1 at l=3 (predicted by logits[2]).
    nll_a = -(2.0 - math.log(math.exp(2.0) + 2.0))
    nll_b = -(1.0 - math.log(math.exp(1.0) + 2.0))
    got = float(sft.answer_cross_entropy(logits, tokens, loss_mask))
    np.testing.assert_allclose(got, (nll_a + nll_b) / 2, rtol=1e-6)


def test_answer_cross_entropy_without_answer_tokens_is_zero():
    logits = jnp.zeros((2, 4, 5))
    assert float(sft.answer_cross_entropy(logits, jnp.zeros((2, 4), jnp.int32), jnp.zeros((2, 4), bool))) == 0.0


def test_waypoint_errors_in_metres():
    scale = (8.0, 8.0, math.pi)
    target = np.zeros((2, 2, 3), np.float32)
    prediction = np.zeros((2, 2, 3), np.float32)
    prediction[0, 0, :2] = (3 / 4, 4 / 4)      # 5 m off at waypoint 0 of sample 0 (its scale: 1/2 of 8)
    prediction[1, 1, :2] = (6 / 8, 8 / 8)      # 10 m off at the final waypoint of sample 1
    prediction[:, :, 2] = 1.0                  # yaw errors do not count
    ade, fde = sft.waypoint_errors(jnp.asarray(prediction), jnp.asarray(target), scale)
    np.testing.assert_allclose(float(ade), (5 + 10) / 4, rtol=1e-6)
    np.testing.assert_allclose(float(fde), (0 + 10) / 2, rtol=1e-6)


def test_split_batch_by_videoqa_ratio():
    from urbanvla_jax.train import config as config_lib

    config = config_lib.load_config("sft.py:small")
    assert recipe.split_batch(config) == (12, 4)          # 16 samples, ratio 0.25


def test_model_config_applies_scale_and_dtype_overrides():
    from urbanvla_jax.models import presets
    from urbanvla_jax.train import config as config_lib

    small = config_lib.load_config("sft.py:small")
    assert recipe.model_config(small).trajectory_scale == (12.0, 4.0, 1.9)
    config_lib.apply_overrides(small, [("model.dtype", "bfloat16")])
    model = recipe.model_config(small)
    assert model.llm.dtype == model.vision.dinov2.dtype == model.vision.siglip.dtype == "bfloat16"
    big = config_lib.load_config("sft.py:navfom7b")
    assert recipe.model_config(big).trajectory_scale == presets.navfom7b().trajectory_scale


def test_frozen_vision_encoders_cost_no_backward_pass(make_synthetic_data):
    """With ``visual/encoder`` frozen, the SFT step's gradient is cheaper by the encoders'
    backward pass, whose FLOPs come from a gradient of the encoders alone (XLA's counts of
    the lowered programs, from shapes: nothing is compiled or run)."""
    import flax.linen as nn
    import jax

    from urbanvla_jax.models import presets
    from urbanvla_jax.models.urbanvla import UrbanVLA, init_params
    from urbanvla_jax.models.vision import DualVisionEncoder
    from urbanvla_jax.train import optim

    config = presets.tiny()
    model = UrbanVLA(config)
    params = nn.unbox(jax.eval_shape(lambda rng: init_params(model, rng), jax.random.key(0)))
    batch = next(make_synthetic_data("tiny", navigation=2, videoqa=0)())
    images = batch["navigation"]["images"]

    def loss(p):
        return sft.sft_loss(p, model, batch, beta=1.0)[0]

    def held(p):
        return loss(optim.frozen_as_constants(p, (r"^visual/encoder/",)))

    def flops(fn, *args):
        return jax.jit(fn).lower(*args).cost_analysis()["flops"]

    encoder = DualVisionEncoder(config.vision)
    pixels = images.reshape(-1, *config.image_size, 3)

    def encoder_sum(p):
        return jnp.sum(encoder.apply({"params": p}, pixels))

    encoder_params = params["visual"]["encoder"]
    encoder_backward = flops(jax.value_and_grad(encoder_sum), encoder_params) - flops(encoder_sum, encoder_params)
    saved = flops(jax.value_and_grad(loss), params) - flops(jax.value_and_grad(held), params)
    # Beyond the encoders' own backward pass, the projector's input gradient (~1 %) goes too.
    assert encoder_backward < saved < 1.05 * encoder_backward, (saved, encoder_backward)


def test_walkway_mse_by_hand_counts_only_the_samples_with_scene_features():
    prediction = jnp.array([[1.0, 2.0], [5.0, 5.0], [0.0, 0.0]])
    target = jnp.array([[0.0, 0.0], [0.0, 0.0], [3.0, 4.0]])
    mask = jnp.array([True, False, True])
    assert float(sft.walkway_mse(prediction, target, mask)) == pytest.approx((1 + 4 + 9 + 16) / 4)
    assert float(sft.walkway_mse(prediction, target, jnp.zeros(3, bool))) == 0.0
