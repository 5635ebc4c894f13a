"""``load_policy``: the params and config of a run's newest checkpoint, SFT or RFT, driving."""
import types

import jax
import numpy as np
import pytest

from urbanvla_jax.checkpoint import Checkpointer
from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import iql, loop, sft
from urbanvla_jax.train.inference import load_policy


def _save(workdir, config, task, rng_seed: int, params_fn=None):
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
    state = init(jax.random.key(rng_seed))
    if params_fn is not None:
        state = state.replace(params=params_fn(state.params, mesh))
    checkpointer = Checkpointer(workdir, async_save=False)
    checkpointer.save(2, state, None, config_lib.to_json(config), force=True)
    checkpointer.close()
    return state


@pytest.fixture(scope="module")
def sft_run(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("sft_run")
    config = config_lib.load_config("configs/sft.py:tiny")
    state = _save(workdir, config, sft.make_task(config, make_data=lambda: None), rng_seed=123)
    return workdir, config, state


def _observation(batch: int):
    """Four cameras and a straight nav-app route 30 m ahead of the agent, heading +x."""
    h, w = 64, 64
    rng = np.random.default_rng(0)
    route = np.zeros((batch, 16, 2))
    route[:, :, 0] = np.linspace(0.0, 30.0, 16)
    return types.SimpleNamespace(
        images=rng.integers(0, 256, (batch, 4, h, w, 3), dtype=np.uint8),
        gnss_pose=np.zeros((batch, 3)),
        nav_route=route,
        nav_route_len=np.full((batch,), 16),
    )


def test_sft_checkpoint_gives_its_params_config_and_a_trajectory(sft_run):
    workdir, config, state = sft_run
    policy = load_policy(workdir)
    assert policy.config == sft.model_config(config)
    assert policy.max_tokens == config.data.max_tokens and policy.frame_stride == config.data.frame_stride
    saved, loaded = jax.tree.leaves_with_path(state.params), jax.tree.leaves_with_path(policy.params)
    assert [p for p, _ in saved] == [p for p, _ in loaded]
    for (path, a), (_, b) in zip(saved, loaded):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path))

    observation = _observation(2)
    trajectory = policy(observation)
    n = policy.config.num_waypoints
    assert trajectory.shape == (2, n, 3) and np.all(np.isfinite(trajectory))
    # A second policy loaded from the same run drives the same way.
    again = load_policy(workdir)(observation)
    np.testing.assert_array_equal(trajectory, again)


def test_rft_checkpoint_drives_with_its_policy_params_only(sft_run, tmp_path):
    sft_dir, _, sft_state = sft_run
    config = config_lib.load_config("configs/rft.py:tiny")
    config_lib.apply_overrides(config, [("init_from", str(sft_dir))])
    task = iql.make_task(config, make_data=lambda: None)
    _save(tmp_path, config, task, rng_seed=7, params_fn=task.warm_start)
    policy = load_policy(tmp_path)
    assert iql.TARGET_Q not in policy.params
    assert set(policy.params) == set(sft_state.params)
    for a, b in zip(jax.tree.leaves(policy.params), jax.tree.leaves(sft_state.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_workdir_without_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="workdir: no checkpoint in"):
        load_policy(tmp_path)
