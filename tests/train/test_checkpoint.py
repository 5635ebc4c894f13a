"""Checkpointer: exact state + iterator restore, corrupt-latest fallback, model-shape mismatch."""
import json
import logging
from pathlib import Path

import grain
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from urbanvla_jax.runs import checkpointer as checkpointer_lib
from urbanvla_jax.runs.checkpointer import Checkpointer
from urbanvla_jax.train.state import TrainState


def _dataset():
    return grain.MapDataset.range(40).shuffle(seed=3).batch(4).to_iter_dataset()


def _state(width: int, step: int) -> TrainState:
    params = {"w": jnp.arange(2 * width, dtype=jnp.float32).reshape(2, width) + step}
    return TrainState.create(params, {"mu": jnp.zeros((2, width))}, jax.random.key(7)).replace(
        step=jnp.int32(step)
    )


def _abstract(state):
    return jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=x.sharding), state)


def _save_steps(tmp_path, steps):
    checkpointer = Checkpointer(tmp_path, keep=3)
    iterator = iter(_dataset())
    consumed = []
    for step in steps:
        consumed.append(next(iterator))
        checkpointer.save(step, _state(3, step), iterator, '{"name": "t"}')
    checkpointer.wait()
    return checkpointer, iterator


def test_restore_is_exact_for_state_and_data_position(tmp_path):
    checkpointer, iterator = _save_steps(tmp_path, [1, 2])
    expected_next = next(iterator)
    fresh = iter(_dataset())
    state, step = checkpointer.restore(_abstract(_state(3, 0)), fresh)
    assert step == 2
    np.testing.assert_array_equal(state.params["w"], _state(3, 2).params["w"])
    np.testing.assert_array_equal(state.rng, jax.random.key_data(jax.random.key(7)))
    np.testing.assert_array_equal(next(fresh), expected_next)
    assert (tmp_path / "checkpoints" / "2" / "config").is_dir()


def test_keep_last_n(tmp_path):
    checkpointer, _ = _save_steps(tmp_path, [1, 2, 3, 4, 5])
    assert checkpointer.steps() == [3, 4, 5]


def test_corrupt_latest_falls_back_to_previous_with_warning(tmp_path, caplog):
    checkpointer, _ = _save_steps(tmp_path, [1, 2])
    for f in (tmp_path / "checkpoints" / "2" / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"not a checkpoint")
    with caplog.at_level(logging.WARNING):
        state, step = checkpointer.restore(_abstract(_state(3, 0)), iter(_dataset()))
    assert step == 1
    np.testing.assert_array_equal(state.params["w"], _state(3, 1).params["w"])
    assert str(Path(tmp_path).resolve() / "checkpoints" / "2") in caplog.text
    assert "falling back" in caplog.text


def test_different_model_shape_is_a_clear_error(tmp_path):
    checkpointer, _ = _save_steps(tmp_path, [1])
    with pytest.raises(ValueError,
                       match=r"different model shape.*2 arrays differ.*: checkpoint \(2, 3\) vs model \(2, 5\)"):
        checkpointer.restore(_abstract(_state(5, 0)), iter(_dataset()))


def test_empty_workdir_restores_nothing(tmp_path):
    assert Checkpointer(tmp_path).restore(_abstract(_state(3, 0)), iter(_dataset())) is None


def _state_file(tmp_path, step):
    files = sorted((f for f in (tmp_path / "checkpoints" / str(step) / "state").rglob("*") if f.is_file()),
                   key=lambda f: f.stat().st_size)
    return files[-1]                                   # the largest: array data


def test_garbled_bytes_are_caught_by_the_digest_and_the_checkpoint_moved_aside(tmp_path, caplog):
    checkpointer, _ = _save_steps(tmp_path, [1, 2])
    target = _state_file(tmp_path, 2)
    data = bytearray(target.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0x5A for b in data[middle:middle + 64])
    target.write_bytes(bytes(data))
    damaged_copy = bytes(data)
    with caplog.at_level(logging.WARNING):
        state, step = checkpointer.restore(_abstract(_state(3, 0)), iter(_dataset()))
    assert step == 1 and "is altered since the checkpoint was saved" in caplog.text
    np.testing.assert_array_equal(state.params["w"], _state(3, 1).params["w"])
    moved = list((tmp_path / "checkpoints_damaged").iterdir())
    assert len(moved) == 1 and moved[0].name.startswith("2-")
    assert (moved[0] / target.relative_to(tmp_path / "checkpoints" / "2")).read_bytes() == damaged_copy
    assert checkpointer.steps() == [1]
    checkpointer.save(2, _state(3, 2), None, '{"name": "t"}')       # the run goes on: step 2 again
    checkpointer.wait()
    assert checkpointer.steps() == [1, 2]


def test_a_truncated_latest_checkpoint_is_moved_aside_and_the_run_saves_it_again(tmp_path):
    checkpointer, _ = _save_steps(tmp_path, [1, 2])
    checkpointer.close()
    for f in (tmp_path / "checkpoints" / "2" / "data").rglob("*"):
        if f.is_file():
            f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])
    again = Checkpointer(tmp_path)
    _, step = again.restore(_abstract(_state(3, 0)), iter(_dataset()))
    assert step == 1
    again.save(2, _state(3, 2), None, '{"name": "t"}')
    again.close()
    assert Checkpointer(tmp_path).steps() == [1, 2]


def test_when_every_checkpoint_is_damaged_the_run_does_not_restart_from_scratch(tmp_path):
    checkpointer, _ = _save_steps(tmp_path, [1])
    target = _state_file(tmp_path, 1)
    target.write_bytes(target.read_bytes()[:-1] + b"\x00")
    with pytest.raises(ValueError, match=r"none of the checkpoints \[1\] is readable .*checkpoints_damaged"):
        checkpointer.restore(_abstract(_state(3, 0)), iter(_dataset()))


def test_the_digest_is_committed_inside_the_checkpoint(tmp_path):
    _save_steps(tmp_path, [1, 2])
    step_dir = tmp_path / "checkpoints" / "2"
    saved = json.loads((step_dir / checkpointer_lib.DIGEST).read_text())
    assert saved == checkpointer_lib.step_digest(step_dir)
    assert any(name.startswith("state/") for name in saved) and any(name.startswith("data/") for name in saved)
    assert not (tmp_path / checkpointer_lib.DIGESTS).exists()


def test_a_checkpoint_whose_digest_cannot_be_written_is_not_committed(tmp_path, monkeypatch):
    checkpointer, iterator = _save_steps(tmp_path, [1])

    def disk_full(step_dir):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(checkpointer_lib, "_write_digest", disk_full)
    checkpointer.save(2, _state(3, 2), iterator, '{"name": "t"}')
    with pytest.raises(Exception, match="No space left on device"):
        checkpointer.wait()
    assert not (tmp_path / "checkpoints" / "2").exists()
    assert Checkpointer(tmp_path).steps() == [1]


def test_a_checkpoint_without_its_digest_is_unverified_moved_aside_and_not_blessed(tmp_path, caplog):
    checkpointer, _ = _save_steps(tmp_path, [1, 2])
    checkpointer.close()
    (tmp_path / "checkpoints" / "2" / checkpointer_lib.DIGEST).unlink()
    target = _state_file(tmp_path, 2)
    data = bytearray(target.read_bytes())
    data[len(data) // 2:len(data) // 2 + 8] = bytes(b ^ 0xFF for b in data[len(data) // 2:len(data) // 2 + 8])
    target.write_bytes(bytes(data))
    again = Checkpointer(tmp_path)
    with caplog.at_level(logging.WARNING):
        state, step = again.restore(_abstract(_state(3, 0)), iter(_dataset()))
    assert step == 1
    np.testing.assert_array_equal(state.params["w"], _state(3, 1).params["w"])
    assert f"{Path(tmp_path).resolve() / 'checkpoints' / '2'} has no digest" in caplog.text
    assert "falling back to the previous one" in caplog.text
    (moved,) = (tmp_path / "checkpoints_damaged").iterdir()
    assert moved.name.startswith("2-") and not (moved / checkpointer_lib.DIGEST).exists()   # never blessed
    assert (moved / target.relative_to(tmp_path / "checkpoints" / "2")).read_bytes() == bytes(data)
    assert again.steps() == [1]
    again.close()
    assert not (tmp_path / checkpointer_lib.DIGESTS).exists()


def test_a_checkpoint_of_an_earlier_version_is_verified_by_its_digest_beside_the_checkpoints(tmp_path):
    checkpointer, _ = _save_steps(tmp_path, [1])
    checkpointer.close()
    step_dir = tmp_path / "checkpoints" / "1"
    (tmp_path / checkpointer_lib.DIGESTS).mkdir()
    (step_dir / checkpointer_lib.DIGEST).rename(tmp_path / checkpointer_lib.DIGESTS / "1.json")
    again = Checkpointer(tmp_path)
    assert again.newest_verified() == 1
    _state_file(tmp_path, 1).write_bytes(b"\x00" * 16)
    with pytest.raises(ValueError, match=r"none of the checkpoints \[1\] is readable"):
        Checkpointer(tmp_path).newest_verified()
    (moved,) = (tmp_path / "checkpoints_damaged").iterdir()
    assert (moved / checkpointer_lib.DIGEST).is_file()               # moved along with the checkpoint
