"""The per-device split of a batch into navigation and VideoQA samples: any batch divisible by the
data-parallel size works, one device keeps the split the README's results were measured with, and
a batch that cannot split is refused before anything is collected, compiled or written."""
import jax
import numpy as np
import pytest

from urbanvla_jax.parallel import mesh as mesh_lib
from urbanvla_jax.train import __main__ as train_main
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, recipe, sft


def _config(batch_size: int, ratio: float, preset: str = "tiny", **extra):
    config = config_lib.load_config(f"sft.py:{preset}")
    overrides = {"batch_size": batch_size, "loss.videoqa_ratio": ratio, **extra}
    return config_lib.apply_overrides(config, [(k, str(v)) for k, v in overrides.items()])


@pytest.mark.parametrize("batch_size, ratio, shards, expected", [
    (16, 0.25, 1, (12, 4)),     # configs/sft.py small on 1 device, as the README measured it
    (4, 0.25, 1, (3, 1)),       # tiny on 1 device
    (16, 0.25, 2, (12, 4)),     # works today (12 and 4 are even): the same split
    (16, 0.25, 4, (12, 4)),
    (32, 0.25, 8, (24, 8)),     # works today on 8 devices: the same split
    (8, 0.25, 8, (8, 0)),       # 1 sample per device: navigation (today 6 + 2 fails on 8 devices)
    (16, 0.25, 8, (16, 0)),     # 2 per device, 0.25 * 2 = 0.5 rounds to 0 (today 12 + 4 fails)
    (24, 0.25, 8, (16, 8)),     # 3 per device, 0.75 rounds to 1 VideoQA (today 18 + 6 fails)
    (12, 0.25, 2, (8, 4)),      # 6 per device, 1.5 rounds to 2 (today 9 + 3 fails on 2 devices)
    (4, 0.9, 1, (1, 3)),        # at least one navigation sample per device (today 0 + 4)
    (256, 0.25, 8, (192, 64)),  # navfom7b on 8 chips
    (10, 0.0, 2, (10, 0)),
])
def test_split_by_hand(batch_size, ratio, shards, expected):
    assert recipe.split_batch(_config(batch_size, ratio), shards) == expected


def test_every_split_that_divides_today_is_kept():
    """Today's rule, round(ratio * batch_size) VideoQA samples, wherever both shares divide by the
    data-parallel size (the only runs that worked): unchanged."""
    kept = 0
    for shards in (1, 2, 4, 8):
        for batch in range(shards, 97, shards):
            for ratio in (0.0, 0.1, 0.2, 0.25, 0.3, 1 / 3, 0.5, 0.75):
                videoqa = round(ratio * batch)
                if batch - videoqa > 0 and videoqa % shards == 0 and (batch - videoqa) % shards == 0:
                    assert recipe.split_batch(_config(batch, ratio), shards) == (batch - videoqa, videoqa)
                    kept += 1
    assert kept > 500


@pytest.mark.parametrize("shards", [2, 8])
def test_any_batch_divisible_by_the_devices_splits(shards):
    for batch in range(shards, 129, shards):
        for ratio in (0.0, 0.1, 0.25, 0.5, 0.75, 0.9):
            navigation, videoqa = recipe.split_batch(_config(batch, ratio), shards)
            assert navigation + videoqa == batch and navigation >= shards
            assert navigation % shards == 0 and videoqa % shards == 0


@pytest.mark.parametrize("devices, batch_size, per_device", [
    (2, 12, (4, 2)),     # 8 + 4
    (8, 8, (1, 0)),      # the batch_size=8 on 8 devices
    (8, 24, (2, 1)),     # 16 + 8
])
def test_the_shares_shard_over_the_mesh(devices, batch_size, per_device):
    """The split's global batches go onto the data-parallel mesh (where a 6-row share of 8 failed)."""
    navigation, videoqa = recipe.split_batch(_config(batch_size, 0.25), devices)
    mesh = mesh_lib.make_mesh({"data": devices}, jax.devices()[:devices])
    batch = {"navigation": {"trajectory": np.zeros((navigation, 8, 3), np.float32)}}
    if videoqa:
        batch["videoqa"] = {"tokens": np.zeros((videoqa, 12), np.int32)}
    arrays = loop.global_batch(batch, mesh)
    for stream, rows in zip(("navigation", "videoqa"), per_device):
        if rows:
            leaf = jax.tree.leaves(arrays[stream])[0]
            assert {s.data.shape[0] for s in leaf.addressable_shards} == {rows}
            assert len(leaf.addressable_shards) == devices


def test_the_pipeline_reads_the_split():
    config = _config(24, 0.25)
    spec = recipe.run_record(config).inputs
    pipe = recipe.pipeline_config(config, spec, ["nav"], ["videoqa"], shards=8)
    assert (pipe.batch_size, pipe.videoqa_batch_size) == (16, 8)
    pipe = recipe.pipeline_config(config, spec, ["nav"], ["videoqa"])
    assert (pipe.batch_size, pipe.videoqa_batch_size) == (18, 6)


def test_a_batch_that_does_not_split_names_batch_size_ratio_and_processes():
    # launch/local_multiprocess.sh 2 --config configs/sft.py:tiny: 2 processes of 4 devices, batch 4
    with pytest.raises(ValueError, match=r"batch_size 4 with loss.videoqa_ratio 0.25 over 8 data-parallel devices "
                                         r"\(mesh data x fsdp\) in 2 JAX processes: expected a batch_size divisible "
                                         r"by the data-parallel size 8 \(e.g. 8\)"):
        recipe.split_batch(_config(4, 0.25), 8, 2)
    with pytest.raises(ValueError, match=r"expected a batch_size divisible by the data-parallel size 8 \(e.g. 8 or "
                                         r"16\)"):
        recipe.split_batch(_config(12, 0.25), 8)
    # A tensor axis across 2 processes: 1 data-parallel device, shares 2 + 1 of 3
    with pytest.raises(ValueError, match=r"batch_size 3 with loss.videoqa_ratio 0.25 over 1 data-parallel devices .* "
                                         r"in 2 JAX processes: its 2 navigation \+ 1 VideoQA samples per step do not "
                                         r"divide among the 2 processes"):
        recipe.split_batch(_config(3, 0.25), 1, 2)


def test_train_refuses_an_unsplittable_batch_before_anything_is_written(tmp_path, capsys):
    config = _config(12, 0.25, **{"eval.at_end": False, "data.cache_dir": tmp_path / "cache"})
    with pytest.raises(ValueError, match=r"batch_size 12 with loss.videoqa_ratio 0.25 over 8 data-parallel devices"):
        loop.train(config, tmp_path / "run", sft.make_task(config), progress=False)
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()
    with pytest.raises(SystemExit):
        train_main.main(["--config", "configs/sft.py:tiny", "--workdir", str(tmp_path / "run"),
                         f"--config.data.cache_dir={tmp_path / 'cache'}", "--config.batch_size=12"])
    assert "batch_size 12 with loss.videoqa_ratio 0.25 over 8 data-parallel devices" in capsys.readouterr().err
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()
    # The dry run describes a run that can start: it refuses the same batch on 8 devices.
    with pytest.raises(SystemExit):
        train_main.main(["--config", "configs/sft.py:tiny", "--dry-run", "--devices", "8", "--config.batch_size=12"])
    assert "batch_size 12 with loss.videoqa_ratio 0.25 over 8 data-parallel devices" in capsys.readouterr().err


def test_a_ratio_that_rounds_to_no_videoqa_says_so(caplog):
    recipe.check_batch_split(_config(16, 0.25), 8, 1)
    assert "loss.videoqa_ratio 0.25 rounds to no VideoQA samples, the run trains on navigation only" in caplog.text


# One compile of the step with both streams over 2 devices, at XLA's lowest backend optimisation
# (this checks values, not speed).
def test_a_batch_that_failed_today_trains_on_two_devices(make_synthetic_data):
    """batch_size 12, ratio 0.25 on 2 devices: today 9 + 3 rows, which do not shard over 2."""
    config = _config(12, 0.25, **{"mesh.data": 2})
    navigation, videoqa = recipe.split_batch(config, 2)
    assert (navigation, videoqa) == (8, 4)
    task = sft.make_task(config, make_data=make_synthetic_data("tiny", navigation, videoqa))
    mesh = mesh_lib.make_mesh(dict(config.mesh), jax.devices()[:2])
    with mesh_lib.use_mesh(mesh):
        init, shardings, _ = loop.create_state(task, mesh, jax.random.key(0))
        state = init(jax.random.key(0))
        batch = loop.global_batch(next(task.make_data()), mesh)
        step = jax.jit(task.step, in_shardings=(shardings, jax.tree.map(lambda x: x.sharding, batch)),
                       out_shardings=(shardings, mesh_lib.replicated(mesh)))
        state, metrics = step.lower(state, batch).compile({"xla_backend_optimization_level": 0})(state, batch)
    assert int(state.step) == 1 and int(state.skipped) == 0
    assert np.isfinite(float(metrics["loss"])) and float(metrics["videoqa_ce"]) > 0
