"""RFT (IQL) job wiring: configs/rft.py, warm start from an SFT checkpoint."""
import jax
import numpy as np
import pytest

from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.runs.checkpointer import Checkpointer
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import iql, loop, rft, sft


@pytest.mark.parametrize("size", ["tiny", "small", "navfom7b"])
def test_rft_config_freezes_the_target_critic_and_keeps_paper_defaults(size):
    config = config_lib.load_config(f"configs/rft.py:{size}")
    assert config.task == "rft"
    assert iql.TARGET_Q in config.optimizer.freeze[0]
    assert (config.iql.expectile, config.iql.beta, config.iql.discount) == (0.7, 3.0, 0.99)
    assert config.iql.target_update_rate == 0.005
    with pytest.raises(AttributeError):
        config.iql.temperature = 1.0          # locked: unknown keys are errors


def test_rft_config_rejects_unknown_size():
    with pytest.raises(ValueError, match="valid sizes"):
        config_lib.load_config("configs/rft.py:huge")


def test_rft_task_requires_a_frozen_target_critic():
    config = config_lib.load_config("configs/rft.py:tiny")
    config_lib.apply_overrides(config, [("init_from", "")])
    with config.unlocked():
        config.optimizer.freeze = ()
    with pytest.raises(ValueError, match="must freeze"):
        rft.make_task(config, make_data=lambda: None)


def test_warm_start_loads_the_sft_params_and_copies_q_into_the_target(tmp_path):
    sft_config = config_lib.load_config("configs/sft.py:tiny")
    sft_task = sft.make_task(sft_config, make_data=lambda: None)
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    init, _, _ = loop.create_state(sft_task, mesh, jax.random.key(0))
    saved = init(jax.random.key(123))        # other seed than any fresh RFT init
    checkpointer = Checkpointer(tmp_path, async_save=False)
    loop.save_checkpoint(checkpointer, sft_task, 1, saved, None, config_lib.to_json(sft_config))
    checkpointer.close()

    rft_config = config_lib.load_config("configs/rft.py:tiny")
    config_lib.apply_overrides(rft_config, [("init_from", str(tmp_path))])
    rft_task = rft.make_task(rft_config, make_data=lambda: None)
    rft_init, _, _ = loop.create_state(rft_task, mesh, jax.random.key(0))
    fresh = rft_init(jax.random.key(0)).params
    warm = rft_task.warm_start(fresh, mesh)
    assert set(warm) == set(saved.params) | {iql.TARGET_Q}
    for a, b in zip(jax.tree.leaves(iql.policy_params(warm)), jax.tree.leaves(saved.params)):
        np.testing.assert_array_equal(a, b)
    for a, b in zip(jax.tree.leaves(warm[iql.TARGET_Q]), jax.tree.leaves(saved.params["q_head"])):
        np.testing.assert_array_equal(a, b)


def test_warm_start_without_checkpoint_names_the_directory(tmp_path):
    rft_config = config_lib.load_config("configs/rft.py:tiny")
    config_lib.apply_overrides(rft_config, [("init_from", str(tmp_path))])
    task = rft.make_task(rft_config, make_data=lambda: None)
    with pytest.raises(ValueError, match="init_from: no checkpoint"):
        task.warm_start({}, None)


def test_collect_accepts_a_checkpoint_policy_and_keys_its_cache_safely():
    from urbanvla_jax.data import collect

    config = collect.CollectConfig(out="x", policy="checkpoint:/runs/sft")
    key = collect.cache_key(config)
    assert key.startswith("pointnav_train_checkpoint_") and "/" not in key
    assert key != collect.cache_key(collect.CollectConfig(out="x", policy="checkpoint:/runs/other"))
    with pytest.raises(ValueError, match="policy: expected one of"):
        collect.CollectConfig(out="x", policy="checkpoint:")
