"""SFT through the real loop: sharded (data=2, fsdp=2, tensor=2) equals 1 device; NaN batches skip."""
import dataclasses

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec

from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.policy import registry
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, sft


def tiny_config(steps: int, mesh=(-1, 1, 1), **extra):
    config = config_lib.load_config("sft.py:tiny")
    overrides = {
        "steps": steps, "log_every": 1, "checkpoint_every": steps, "eval.at_end": False,
        "mesh.data": mesh[0], "mesh.fsdp": mesh[1], "mesh.tensor": mesh[2], **extra,
    }
    return config_lib.apply_overrides(config, [(k, str(v)) for k, v in overrides.items()])


def test_state_is_created_sharded_with_moments_following_params(make_synthetic_data):
    config = tiny_config(5, mesh=(2, 2, 2))
    task = sft.make_task(config, make_data=make_synthetic_data("tiny", 4, 4))
    mesh = mesh_lib.make_mesh(dict(config.mesh))
    _, shardings, abstract = loop.create_state(task, mesh, jax.random.key(0))
    gate = ("llm", "layers", "mlp", "gate_proj", "kernel")
    param = shardings.params
    for k in gate:
        param = param[k]
    assert param.spec == PartitionSpec(None, "fsdp", "tensor")
    moments = [
        s for p, s in jax.tree_util.tree_flatten_with_path(shardings.opt_state)[0]
        if "/".join(str(getattr(k, "key", getattr(k, "name", k))) for k in p).endswith("/".join(gate))
    ]
    assert len(moments) == 2 and all(s.spec == param.spec for s in moments)   # Adam mu and nu
    assert shardings.step.spec == PartitionSpec()


# Two compiles of the train step (one SPMD-partitioned over 8 devices): ~1 minute on 2 cores.
def test_five_steps_on_2x2x2_mesh_equal_one_device(tmp_path, make_synthetic_data):
    # Navigation only: the VideoQA term is a second model pass that doubles the compile time;
    # its loss is covered in test_sft_loss and its model pass under a mesh by the model tests.
    data = make_synthetic_data("tiny", 4, 0)
    one = tiny_config(5, mesh=(1, 1, 1), batch_size=4, **{"loss.videoqa_ratio": 0.0})
    loop.train(one, tmp_path / "one", sft.make_task(one, make_data=data), progress=False,
               devices=jax.devices()[:1])
    eight = tiny_config(5, mesh=(2, 2, 2), batch_size=4, **{"loss.videoqa_ratio": 0.0})
    loop.train(eight, tmp_path / "eight", sft.make_task(eight, make_data=data), progress=False)
    rows_one, rows_eight = loop.read_metrics(tmp_path / "one"), loop.read_metrics(tmp_path / "eight")
    assert [r["step"] for r in rows_one] == [1, 2, 3, 4, 5] == [r["step"] for r in rows_eight]
    for key in ("loss", "trajectory_mse", "ade_m", "grad_norm"):
        np.testing.assert_allclose([r[key] for r in rows_eight], [r[key] for r in rows_one],
                                   rtol=2e-5, err_msg=key)
    # The loss moves: the 5 steps really train.
    assert rows_one[-1]["loss"] != rows_one[0]["loss"]
    assert (tmp_path / "eight" / "curves.png").stat().st_size > 0
    assert (tmp_path / "eight" / "config.json").is_file()
    assert any((tmp_path / "eight" / "tensorboard").iterdir())


def test_nan_target_skips_update_and_counts(make_synthetic_data):
    config = tiny_config(5, mesh=(1, 1, 1), **{"loss.videoqa_ratio": 0.0})
    data = make_synthetic_data("tiny", 2, 0)
    task = sft.make_task(config, make_data=data)
    mesh = mesh_lib.make_mesh(dict(config.mesh), jax.devices()[:1])
    init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
    state = init(jax.random.key(0))
    before = jax.device_get(state)
    batches = data()
    bad = next(batches)
    bad["navigation"]["trajectory"][0, 3, 1] = np.nan
    # Lowest XLA backend optimisation: this checks values, not speed, and compiles ~3x faster.
    step = jax.jit(task.step).lower(state, bad).compile({"xla_backend_optimization_level": 0})
    state, metrics = step(state, bad)
    assert np.isnan(float(metrics["loss"]))
    assert int(state.skipped) == 1 and int(state.step) == 1
    for a, b in zip(jax.tree.leaves((state.params, state.opt_state)),
                    jax.tree.leaves((before.params, before.opt_state))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    state, metrics = step(state, next(batches))
    assert np.isfinite(float(metrics["loss"])) and int(state.skipped) == 1
    changed = [not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(state.params), jax.tree.leaves(before.params))]
    assert any(changed)


def test_batch_not_divisible_by_mesh_is_a_clear_error():
    mesh = mesh_lib.make_mesh({"data": 4, "fsdp": 2, "tensor": 1})
    with pytest.raises(ValueError, match="global batch of 6 rows is not divisible by the data x fsdp mesh size 8"):
        loop.global_batch({"navigation": {"trajectory": np.zeros((6, 8, 3), np.float32)}}, mesh)


def test_data_and_validation_are_made_outside_the_mesh(tmp_path, sft_run, observation, make_synthetic_data):
    """Making the data may drive a learned policy (a DAgger collection) and the check may collect
    episodes: both run as programs of their own, which the training mesh must not constrain."""
    workdir, _, _ = sft_run
    made = []

    def drive_learner():
        policy = registry.make_policy(f"checkpoint:{workdir}")
        policy.reset(2)
        made.append(np.asarray(policy(observation(2))).shape)
        return make_synthetic_data("tiny", 4, 0)()

    config = tiny_config(2, mesh=(1, 1, 1), batch_size=4, **{"loss.videoqa_ratio": 0.0})
    task = sft.make_task(config, make_data=drive_learner)
    task = dataclasses.replace(task, validate_every=1, make_validation=lambda: (
        made.append(jax.sharding.get_abstract_mesh().empty) or (lambda params: {"checked": 1.0})))
    loop.train(config, tmp_path / "run", task, progress=False, devices=jax.devices()[:1])
    assert made == [(2, 8, 3), True]
    rows = loop.read_metrics(tmp_path / "run")
    assert [r["checked"] for r in rows] == [1.0, 1.0]
