"""Roadbook token: the MLP by hand, where it enters the sequence, and bad input."""
import dataclasses
import functools

import flax.linen as nn
import jax
import numpy as np
import pytest
from scipy.special import erf

from urbanvla_jax.models import presets
from urbanvla_jax.models.roadbook_token import RoadbookToken
from urbanvla_jax.models.urbanvla import UrbanVLA, dummy_inputs, init_params, navigation_keys

CFG = presets.tiny()
MODEL = UrbanVLA(CFG)
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def test_token_is_the_mlp_of_the_scaled_waypoints_by_hand():
    rng = np.random.default_rng(0)
    waypoints = rng.normal(0.0, 8.0, (3, 5, 2)).astype(np.float32)
    module = RoadbookToken(width=6, hidden=4, scale_m=10.0)
    params = nn.unbox(module.init(jax.random.key(0), waypoints)["params"])
    params = jax.tree.map(lambda p: rng.normal(0.0, 0.5, p.shape).astype(np.float32), params)
    got = np.asarray(module.apply({"params": params}, waypoints))

    x = waypoints.reshape(3, 10).astype(np.float64) / 10.0
    h = x @ params["dense_0"]["kernel"] + params["dense_0"]["bias"]
    h = 0.5 * h * (1.0 + erf(h / np.sqrt(2.0)))                  # exact GELU
    want = h @ params["dense_1"]["kernel"] + params["dense_1"]["bias"]
    assert got.shape == (3, 1, 6)
    np.testing.assert_allclose(got[:, 0], want, rtol=1e-5, atol=1e-6)


@pytest.fixture(scope="module")
def params():
    return nn.unbox(_jit(lambda rng: init_params(MODEL, rng))(jax.random.key(1)))


def _navigate(params, inputs):
    return _jit(lambda p, x: MODEL.apply({"params": p}, **x, method=UrbanVLA.navigate))(params, inputs)


def _videoqa(params, inputs):
    return _jit(lambda p, x: MODEL.apply({"params": p}, **x, method=UrbanVLA.videoqa))(params, inputs)


def _inputs(seed):
    inputs = dummy_inputs(CFG, batch_size=2, num_tokens=5)
    rng = np.random.default_rng(seed)
    inputs["images"] = rng.integers(0, 256, inputs["images"].shape, dtype=np.uint8)
    inputs["tokens"] = rng.integers(4, CFG.llm.vocab_size, inputs["tokens"].shape, dtype=np.int32)
    inputs["roadbook"] = rng.normal(0.0, 5.0, inputs["roadbook"].shape).astype(np.float32)
    return inputs


def test_trajectory_reads_the_roadbook_and_videoqa_does_not(params):
    inputs = _inputs(2)
    turned = {**inputs, "roadbook": inputs["roadbook"] * np.array([1.0, -1.0], np.float32)}
    a, b = _navigate(params, inputs), _navigate(params, turned)
    assert np.abs(np.asarray(a.trajectory) - np.asarray(b.trajectory)).max() > 1e-4
    text_only = {k: v for k, v in inputs.items() if k != "roadbook"}
    np.testing.assert_array_equal(np.asarray(_videoqa(params, inputs)), np.asarray(_videoqa(params, text_only)))


def test_text_only_config_has_no_token_and_needs_no_roadbook():
    config = dataclasses.replace(CFG, roadbook_waypoints=0)
    abstract = jax.eval_shape(lambda rng: init_params(UrbanVLA(config), rng), jax.random.key(0))
    assert "roadbook_token" not in abstract
    assert navigation_keys(config) == navigation_keys(CFG)[:-1]
    assert "roadbook" not in dummy_inputs(config)


def test_missing_or_misshapen_roadbook_is_named(params):
    inputs = _inputs(3)
    with pytest.raises(ValueError, match=r"missing \['roadbook'\]"):
        _navigate(params, {k: v for k, v in inputs.items() if k != "roadbook"})
    with pytest.raises(ValueError, match=r"roadbook: expected float waypoints of shape \(2, 20, 2\)"):
        _navigate(params, {**inputs, "roadbook": inputs["roadbook"][:, :10]})
