"""``policy.checkpoint``: a run's policy from its own ``params`` / ``policy`` items, SFT or RFT."""
import jax
import numpy as np
import pytest

from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.policy import checkpoint as policy_checkpoint
from urbanvla_jax.runs.checkpointer import Checkpointer
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import iql, loop, recipe, rft, sft


def test_sft_checkpoint_gives_its_params_record_and_a_trajectory(sft_run, observation):
    workdir, config, state = sft_run
    policy = policy_checkpoint.load_policy(workdir)
    assert policy.record == recipe.policy_record(config, recipe.model_config(config))
    spec = policy.spec
    assert (spec.max_tokens, spec.frame_stride) == (config.data.max_tokens, config.data.frame_stride)
    assert spec.azimuths == pytest.approx((0.0, np.pi / 2, -np.pi / 2, np.pi))
    saved, loaded = jax.tree.leaves_with_path(state.params), jax.tree.leaves_with_path(policy.params)
    assert [p for p, _ in saved] == [p for p, _ in loaded]
    for (path, a), (_, b) in zip(saved, loaded):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path))

    observation = observation(2)
    trajectory = policy(observation)
    assert trajectory.shape == (2, spec.num_waypoints, 3) and np.all(np.isfinite(trajectory))
    assert set(policy.timings) == {"inputs", "compute"}
    # A second policy loaded from the same run drives the same way.
    again = policy_checkpoint.load_policy(workdir)(observation)
    np.testing.assert_array_equal(trajectory, again)


def test_rft_checkpoint_drives_with_its_policy_params_only(sft_run, save_run, tmp_path):
    sft_dir, _, sft_state = sft_run
    config = config_lib.load_config("configs/rft.py:tiny")
    config_lib.apply_overrides(config, [("init_from", str(sft_dir))])
    task = rft.make_task(config, make_data=lambda: None)
    save_run(tmp_path, config, task, rng_seed=7, params_fn=task.warm_start)
    policy = policy_checkpoint.load_policy(tmp_path)
    assert iql.TARGET_Q not in policy.params
    assert set(policy.params) == set(sft_state.params)
    for a, b in zip(jax.tree.leaves(policy.params), jax.tree.leaves(sft_state.params)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_workdir_without_checkpoint_is_a_clear_error_and_creates_nothing(tmp_path):
    with pytest.raises(ValueError, match="workdir: no checkpoint in"):
        policy_checkpoint.load_policy(tmp_path)
    missing = tmp_path / "nonexistent"
    with pytest.raises(ValueError, match="workdir: no checkpoint in .*nonexistent"):
        policy_checkpoint.load_policy(missing)
    assert not missing.exists()


def test_checkpoint_without_a_policy_item_names_the_cause(tmp_path):
    config = config_lib.load_config("configs/sft.py:tiny")
    task = sft.make_task(config, make_data=lambda: None)
    mesh = mesh_lib.make_mesh({"data": 1}, jax.devices()[:1])
    init, _, _ = loop.create_state(task, mesh, jax.random.key(0))
    checkpointer = Checkpointer(tmp_path, async_save=False)
    checkpointer.save(1, init(jax.random.key(0)), None, config_lib.to_json(config), force=True)
    checkpointer.close()
    with pytest.raises(ValueError, match="no readable checkpoint with a 'policy' item.*retrain"):
        policy_checkpoint.load_policy(tmp_path)


def test_record_round_trips_through_json_and_rejects_a_mismatched_spec(sft_run):
    _, config, _ = sft_run
    record = recipe.policy_record(config, recipe.model_config(config))
    again = policy_checkpoint.PolicyRecord.from_json(record.to_json())
    assert again == record
    assert again.tokenizer().encode("turn left in 30 meters") == record.tokenizer().encode("turn left in 30 meters")
    data = record.to_json()
    data["inputs"] = {**data["inputs"], "num_frames": data["inputs"]["num_frames"] + 1}
    with pytest.raises(ValueError, match="inputs.num_frames"):
        policy_checkpoint.PolicyRecord.from_json(data)
    data = {**record.to_json(), "format": "something/9"}
    with pytest.raises(ValueError, match="format"):
        policy_checkpoint.PolicyRecord.from_json(data)
