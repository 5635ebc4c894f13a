"""UrbanVLA assembly: masks and positions, KV-cache decoding, IQL heads, bad input, 8-device mesh."""
import dataclasses
import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from urbanvla_jax.models import heads, presets
from urbanvla_jax.models.urbanvla import (
    UrbanVLA,
    init_params,
    sequence_mask_and_positions,
    validate_inputs,
)
from urbanvla_jax.parallel import mesh as mesh_lib

CFG = presets.tiny()
MODEL = UrbanVLA(CFG)
# These programs are tiny: XLA:CPU's backend optimisation would cost far more compile
# time than it saves at run time.
_jit = functools.partial(jax.jit, compiler_options={"xla_backend_optimization_level": 0})


def _inputs(seed=0, batch=2, frames=2, cameras=4, length=6, config=CFG):
    rng = np.random.default_rng(seed)
    h, w = config.image_size
    return {
        "images": rng.integers(0, 256, (batch, frames, cameras, h, w, 3), dtype=np.uint8),
        "frame_mask": np.ones((batch, frames), bool),
        "frame_time": -0.5 * np.arange(frames - 1, -1, -1, dtype=np.float32)[None].repeat(batch, 0),
        "azimuth": np.linspace(0, 2 * np.pi, cameras, endpoint=False, dtype=np.float32)[None]
        .repeat(batch, 0),
        "camera_mask": np.ones((batch, cameras), bool),
        "tokens": rng.integers(4, config.llm.vocab_size, (batch, length), dtype=np.int32),
        "token_mask": np.ones((batch, length), bool),
        **({"roadbook": rng.normal(0.0, 5.0, (batch, config.roadbook_waypoints, 2)).astype(np.float32)}
           if config.roadbook_waypoints else {}),
    }


def _random_params(abstract, seed=0):
    """Host-side random params of the model's tree (no init compile): N(0, 0.05), norms ~1."""
    rng = np.random.default_rng(seed)

    def fill(path, leaf):
        noise = rng.normal(0.0, 0.05, leaf.shape).astype(np.float32)
        return noise + (1.0 if path[-1].key == "scale" else 0.0)

    return jax.tree_util.tree_map_with_path(fill, nn.unbox(abstract))


@pytest.fixture(scope="module")
def abstract():
    return jax.eval_shape(lambda rng: init_params(MODEL, rng), jax.random.key(0))


@pytest.fixture(scope="module")
def params(abstract):
    return _random_params(abstract)


@_jit
def _navigate(params, inputs):
    return MODEL.apply({"params": params}, **inputs, method=UrbanVLA.navigate)


@_jit
def _videoqa(params, inputs):
    return MODEL.apply({"params": params}, **inputs, method=UrbanVLA.videoqa)


def _assert_same_nav(a, b, atol=1e-5):
    np.testing.assert_allclose(a.trajectory, b.trajectory, atol=atol, rtol=0)
    np.testing.assert_allclose(a.value_state, b.value_state, atol=atol, rtol=0)


def _padded_inputs(seed):
    """Batch of 2 with an oldest padded frame, a padded 4th camera and 3 padded tokens."""
    inputs = _inputs(seed=seed, length=7)
    inputs["frame_mask"][:, 0] = False
    inputs["camera_mask"][:, 3] = False
    inputs["token_mask"][:, 4:] = False
    return inputs


def test_every_parameter_is_logically_partitioned(abstract):
    leaves = jax.tree.leaves(abstract, is_leaf=lambda x: isinstance(x, nn.Partitioned))
    unnamed = [x for x in leaves if not isinstance(x, nn.Partitioned)]
    assert leaves and not unnamed
    assert set(abstract) == {"visual", "llm", "action_query", "action_head", "q_head", "v_head",
                             "roadbook_token"}


def test_padded_frame_camera_token_content_is_ignored(params):
    base = _padded_inputs(seed=1)
    changed = {k: v.copy() for k, v in base.items()}
    rng = np.random.default_rng(2)
    changed["images"][:, 0] = rng.integers(0, 256, changed["images"][:, 0].shape, dtype=np.uint8)
    changed["images"][:, :, 3] = rng.integers(0, 256, changed["images"][:, :, 3].shape, dtype=np.uint8)
    changed["frame_time"][:, 0] = -7.0
    changed["azimuth"][:, 3] = 1.234
    changed["tokens"][:, 4:] = rng.integers(0, CFG.llm.vocab_size, (2, 3), dtype=np.int32)
    nav = _navigate(params, base)
    assert nav.trajectory.shape == (2, CFG.num_waypoints, 3) and nav.trajectory.dtype == jnp.float32
    assert nav.value_state.shape == (2, CFG.llm.hidden_size)
    _assert_same_nav(nav, _navigate(params, changed), atol=1e-6)
    logits = _videoqa(params, base)
    assert logits.shape == (2, 7, CFG.llm.vocab_size)
    np.testing.assert_allclose(logits[:, :4], _videoqa(params, changed)[:, :4], atol=1e-5, rtol=0)
    # A valid frame's content does matter (the checks above are not vacuous).
    changed["images"][:, 1, 0] = 255 - changed["images"][:, 1, 0]
    assert not np.allclose(nav.trajectory, _navigate(params, changed).trajectory, atol=1e-4)


def test_padding_equals_leaving_it_out(params):
    """Same valid content with and without padding slots: equal outputs (positions skip padding)."""
    padded = _padded_inputs(seed=3)
    compact = {
        "images": padded["images"][:, 1:, :3],
        "frame_mask": padded["frame_mask"][:, 1:],
        "frame_time": padded["frame_time"][:, 1:],
        "azimuth": padded["azimuth"][:, :3],
        "camera_mask": padded["camera_mask"][:, :3],
        "tokens": padded["tokens"][:, :4],
        "token_mask": padded["token_mask"][:, :4],
        "roadbook": padded["roadbook"],
    }
    _assert_same_nav(_navigate(params, padded), _navigate(params, compact))


def test_mask_and_positions_by_hand():
    # T = 2 frames x C = 2 cameras; blocks (t, c) = 0:(0,0) 1:(0,1) 2:(1,0) 3:(1,1).
    block_index = np.array([0, 0, 1, 1, 2, 2, 2, 3, 3, 3])
    frame_mask = np.array([[False, True], [True, True]])
    camera_mask = np.array([[True, True], [True, False]])
    token_mask = np.array([[True, True, False], [True, True, True]])
    mask, positions = sequence_mask_and_positions(frame_mask, camera_mask, block_index, token_mask, 1)
    np.testing.assert_array_equal(mask, [
        [0, 0, 0, 0, 1, 1, 1, 1, 1, 1, 1, 1, 0, 1],
        [1, 1, 0, 0, 1, 1, 1, 0, 0, 0, 1, 1, 1, 1],
    ])
    np.testing.assert_array_equal(positions, [
        [0, 0, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 7, 8],
        [0, 1, 1, 1, 2, 3, 4, 4, 4, 4, 5, 6, 7, 8],
    ])


def test_value_heads_read_stop_gradient_state(params):
    state = jax.random.normal(jax.random.key(1), (3, CFG.llm.hidden_size))
    action = jax.random.normal(jax.random.key(2), (3, CFG.num_waypoints, 3))
    # A target critic is the same tree with other q_head params (e.g. Polyak averages).
    target_params = dict(params, q_head=jax.tree.map(lambda x: 0.5 * x, params["q_head"]))

    @_jit
    def run(state, action):
        value = lambda p, s: MODEL.apply({"params": p}, s, action, method=UrbanVLA.value)  # noqa: E731
        q_target = MODEL.apply({"params": target_params}, state, action, method=UrbanVLA.q_values)
        grad = jax.grad(lambda s: jnp.sum(value(params, s).q) + jnp.sum(value(params, s).v))(state)
        reference_q = heads.QHead(CFG.value_head_hidden).apply({"params": params["q_head"]}, state, action)
        reference_v = heads.VHead(CFG.value_head_hidden).apply({"params": params["v_head"]}, state)
        return value(params, state), q_target, grad, reference_q, reference_v

    out, q_target, grad, reference_q, reference_v = run(state, action)
    assert out.q.shape == (3, 2) and out.v.shape == (3,)
    np.testing.assert_allclose(out.q, reference_q, rtol=1e-6)
    np.testing.assert_allclose(out.v, reference_v, rtol=1e-6)
    assert q_target.shape == (3, 2) and not np.allclose(q_target, out.q)
    np.testing.assert_array_equal(grad, np.zeros_like(grad))
    with pytest.raises(ValueError, match=r"action: expected shape \(3, 8, 3\)"):
        MODEL.apply({"params": params}, state, action[:, :4], method=UrbanVLA.q_values)


def _bad(name, fix):
    inputs = _inputs()
    fix(inputs)
    return pytest.param(inputs, name, id=name)


@pytest.mark.parametrize(
    "inputs, pattern",
    [
        _bad("images.*channels-first", lambda d: d.update(images=d["images"].transpose(0, 1, 2, 5, 3, 4))),
        _bad(r"images: expected \(H, W\) = \(64, 64\)", lambda d: d.update(images=d["images"][:, :, :, :32])),
        _bad("images: expected dtype uint8", lambda d: d.update(images=d["images"].astype(np.float32))),
        _bad(r"images: expected 1..2 frames.*got 3",
             lambda d: d.update(images=np.concatenate([d["images"], d["images"][:, :1]], 1),
                                frame_mask=np.ones((2, 3), bool), frame_time=np.zeros((2, 3), np.float32))),
        _bad(r"frame_mask: expected shape \(2, 2\), got \(2, 3\)",
             lambda d: d.update(frame_mask=np.ones((2, 3), bool))),
        _bad(r"tokens: expected ids in \[0, 2048\), got values in \[.*, 2048\]",
             lambda d: d["tokens"].__setitem__((0, 0), 2048)),
        _bad("tokens: expected an integer dtype", lambda d: d.update(tokens=d["tokens"].astype(np.float32))),
        _bad(r"token_mask: expected shape \(2, 6\)", lambda d: d.update(token_mask=np.ones((2, 5), bool))),
        _bad("missing \\['azimuth'\\]", lambda d: d.pop("azimuth")),
    ],
)
def test_bad_inputs_raise_value_error_naming_the_argument(params, inputs, pattern):
    with pytest.raises(ValueError, match=pattern):
        validate_inputs(CFG, **inputs)
    with pytest.raises(ValueError, match=pattern):
        MODEL.apply({"params": params}, **inputs, method=UrbanVLA.navigate)


def test_small_on_8_device_mesh_equals_one_device():
    """(data, fsdp, tensor) = (2, 2, 2): params created sharded; outputs equal the 1-device run."""
    cfg = presets.small()
    model = UrbanVLA(cfg)
    inputs = _inputs(seed=7, batch=4, frames=cfg.max_frames, cameras=cfg.num_cameras, length=12, config=cfg)
    inputs["frame_mask"][0, :2] = False
    inputs["token_mask"][1, 8:] = False
    forward = lambda p, x: model.apply({"params": p}, **x)  # noqa: E731

    mesh = mesh_lib.make_mesh({"data": 2, "fsdp": 2, "tensor": 2})
    in_shardings = {
        k: mesh_lib.logical_sharding(mesh, ("batch",) + (None,) * (v.ndim - 1)) for k, v in inputs.items()
    }
    with mesh_lib.use_mesh(mesh):
        # Created sharded: abstract shapes -> shardings -> jit init writing straight into them.
        abstract = jax.eval_shape(lambda rng: init_params(model, rng), jax.random.key(0))
        shardings = mesh_lib.tree_shardings(mesh, abstract)
        boxed = _jit(init_params, static_argnums=0, out_shardings=shardings)(model, jax.random.key(0))
        sharded_params = nn.unbox(boxed)
        sharded = _jit(forward)(sharded_params, jax.device_put(inputs, in_shardings))
    kernel = sharded_params["action_head"]["dense_0"]["kernel"]  # logical ("embed", "mlp")
    assert kernel.sharding.spec == jax.sharding.PartitionSpec("fsdp", "tensor")
    assert len(kernel.addressable_shards) == 8 and kernel.addressable_shards[0].data.shape == (128, 128)

    host_params = jax.device_get(sharded_params)
    single = _jit(forward)(host_params, inputs)
    for name, a, b in zip(single._fields, sharded, single):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-5, rtol=1e-5, err_msg=name)


def test_the_walkway_head_pools_only_the_frames_that_exist():
    config = dataclasses.replace(CFG, walkway_fields=6)
    model = UrbanVLA(config)
    abstract = jax.eval_shape(lambda rng: init_params(model, rng), jax.random.key(0))
    params = _random_params(abstract, seed=3)
    navigate = _jit(lambda p, x: model.apply({"params": p}, **x, method=UrbanVLA.navigate))
    inputs = _inputs(seed=1, config=config)
    inputs["frame_mask"][:, 0] = False                       # the oldest frame is before the start
    out = navigate(params, inputs)
    assert out.walkway.shape == (2, 6) and np.isfinite(np.asarray(out.walkway)).all()
    other = {**inputs, "images": inputs["images"].copy()}
    other["images"][:, 0] = 255 - other["images"][:, 0]     # what the masked frame holds changes nothing
    np.testing.assert_allclose(navigate(params, other).walkway, out.walkway, atol=1e-7)
    other["images"][:, 1] = 255 - other["images"][:, 1]     # the frame that exists does
    assert np.abs(np.asarray(navigate(params, other).walkway) - np.asarray(out.walkway)).max() > 1e-5
    assert MODEL.apply({"params": _random_params(jax.eval_shape(lambda r: init_params(MODEL, r), jax.random.key(0)))},
                       **_inputs(), method=UrbanVLA.navigate).walkway is None
