"""The perception stage: the probe on a synthetic linear case, the frame stream, bitwise resume,
the cache keyed by config, and SFT starting from its encoders."""
import shutil
from pathlib import Path

import jax
import numpy as np
import pytest

from urbanvla_jax import pytree
from urbanvla_jax.data import perception as frames_lib
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, perception, probe, sft


def test_ridge_recovers_a_linear_map():
    """Noiseless y = x w + b: ridge with a vanishing penalty is least squares, which recovers w, b."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(400, 6)) * np.array([1.0, 10.0, 0.1, 3.0, 1.0, 5.0]) + 7.0
    w = rng.normal(size=(6, 2))
    b = np.array([0.5, -2.0])
    y = x @ w + b
    got_w, got_b = probe.fit_ridge(x, y, 1e-12)
    np.testing.assert_allclose(got_w, w, rtol=1e-6, atol=1e-8)
    np.testing.assert_allclose(got_b, b, rtol=1e-6, atol=1e-6)
    (_, _), strength = probe.fit_probe(x, y)
    assert strength == min(probe.RIDGE_STRENGTHS)


def test_ridge_shrinks_towards_the_mean():
    """A huge penalty predicts the targets' mean for every row."""
    rng = np.random.default_rng(1)
    x, y = rng.normal(size=(50, 3)), rng.normal(size=(50, 1))
    model = probe.fit_ridge(x, y, 1e9)
    np.testing.assert_allclose(probe.predict(model, x), np.full((50, 1), y.mean()), atol=1e-6)


def test_ridge_rejects_mismatched_rows():
    with pytest.raises(ValueError, match="features, targets"):
        probe.fit_ridge(np.zeros((4, 2)), np.zeros((3, 1)), 1.0)


def _tiny():
    return config_lib.load_config("configs/perception.py:tiny")


def test_frame_stream_is_deterministic_and_resumes():
    config = _tiny()
    source = perception.frame_source(config)
    stream = frames_lib.make_stream(source, config.batch_size, shard=(0, 1))
    first = iter(stream)
    next(first)
    state = first.get_state()
    expected = next(first)
    again = iter(stream)
    again.set_state(state)
    got = next(again)
    for key, value in expected.items():
        np.testing.assert_array_equal(got[key], value)
    assert expected["images"].shape == (8, 4, 64, 64, 3)
    assert expected["semantic"].shape == (8, 4, 4, 4, 9)
    np.testing.assert_allclose(expected["semantic"].sum(-1), 1.0, rtol=1e-6)
    # Process 1 of 2 reads the second half of each global batch.
    half = next(iter(frames_lib.make_stream(source, config.batch_size, shard=(1, 2))))
    whole = next(iter(stream))
    np.testing.assert_array_equal(half["images"], whole["images"][4:])


def test_poses_stay_out_of_buildings_and_near_the_route():
    config = frames_lib.FrameConfig(scenes=1, lateral_m=2.5, heading_rad=0.6)
    scene = frames_lib.make_scene(config, 0)
    poses = frames_lib.sample_poses(scene, config, np.random.default_rng(0), 256)
    assert not frames_lib._building(scene.world, poses[:, :2]).any()
    labels = perception.walkway_lib.walkway_geometry(scene.world, scene.route, poses)
    assert np.abs(labels[:, 0]).max() <= 2.5 + 1e-3
    assert np.abs(labels[:, 1]).max() <= 0.6 + 0.2        # plus the route's own bend near corners


def _metrics(workdir):
    return loop.read_metrics(workdir)


def test_stage_resumes_bitwise(tmp_path):
    """A run whose last checkpoint is lost (killed after step 2's) resumes there and logs the same
    losses, bit for bit, as the uninterrupted run (the frame stream's position is checkpointed)."""
    config = config_lib.apply_overrides(_tiny(), [("eval.at_end", "false")])
    full = tmp_path / "full"
    assert loop.train(config, full, perception.make_task(config), progress=False)["step"] == config.steps
    assert loop.finished_steps(full) == [2, 4]
    resumed = tmp_path / "resumed"
    shutil.copytree(full, resumed)
    shutil.rmtree(resumed / "checkpoints" / "4")
    loop.train(config, resumed, perception.make_task(config), progress=False)
    a, b = _metrics(full), _metrics(resumed)
    assert [r["step"] for r in b] == [1, 2, 3, 4]
    assert [r["loss"] for r in a] == [r["loss"] for r in b]


def test_cache_entry_follows_the_config(tmp_path):
    tiny, tiny_config = perception.stage_dir("perception.py:tiny", str(tmp_path / "datasets"))
    small, _ = perception.stage_dir("perception.py:small", str(tmp_path / "datasets"))
    assert tiny != small and tiny.parent == small.parent == tmp_path / "perception"
    edited = tmp_path / "perception_edited.py"
    text = Path(config_lib.resolve_config_path("configs/perception.py")).read_text()
    edited.write_text(text.replace('"lateral_m": 2.5', '"lateral_m": 2.0'))
    other, _ = perception.stage_dir(f"{edited}:tiny", str(tmp_path / "datasets"))
    assert other != tiny and other.name.startswith("perception_tiny-")
    with pytest.raises(ValueError, match="not a perception one"):
        perception.stage_dir("sft.py:tiny", str(tmp_path / "datasets"))


def _sft_tiny(tmp_path, vision):
    config = config_lib.load_config("configs/sft.py:tiny")
    return config_lib.apply_overrides(config, [("init.vision", vision),
                                               ("data.cache_dir", str(tmp_path / "datasets"))])


def test_sft_refuses_encoders_of_another_preset(tmp_path):
    stage = tmp_path / "stage"
    loop.train(_tiny(), stage, perception.make_task(_tiny()), progress=False)
    config = config_lib.load_config("configs/sft.py:small")
    config = config_lib.apply_overrides(config, [("init.vision", str(stage))])
    with pytest.raises(ValueError, match="init.vision: the perception run's vision"):
        sft.make_task(config, make_data=lambda: None)
    spec = config_lib.apply_overrides(config_lib.load_config("configs/sft.py:small"),
                                      [("init.vision", "perception.py:tiny")])
    with pytest.raises(ValueError, match="init.vision: the perception run's vision"):
        sft.make_task(spec, make_data=lambda: None)


def test_sft_trains_the_stage_first_and_starts_from_its_encoders(tmp_path):
    config = _sft_tiny(tmp_path, "perception.py:tiny")
    config.unlock()
    config.steps, config.eval.at_end = 1, False
    task = sft.make_task(config, make_data=lambda: None)
    stage, _ = perception.stage_dir("perception.py:tiny", config.data.cache_dir)
    assert task.prepare is not None and not stage.exists()
    task.prepare()
    trained, _, _ = perception.restore_params(stage)
    # Now cached: a new task needs no stage, and its warm start puts the encoders in place.
    task = sft.make_task(config, make_data=lambda: None)
    assert task.prepare is None and "init.vision" in task.init_report
    fresh = jax.jit(lambda rng: loop._values(task.init_params(rng)))(jax.random.key(0))
    started = task.warm_start(fresh, None)
    ours = pytree.flatten_dict(started["visual"]["encoder"])
    theirs = pytree.flatten_dict(trained[perception.ENCODER])
    assert ours.keys() == theirs.keys()
    for path in ours:
        np.testing.assert_array_equal(np.asarray(ours[path]), np.asarray(theirs[path]))
    projector = pytree.flatten_dict(started["visual"]["projector"])
    for path, value in pytree.flatten_dict(fresh["visual"]["projector"]).items():
        np.testing.assert_array_equal(np.asarray(projector[path]), np.asarray(value))
