"""A run directory is the run's: foreign folders refused, one trainer at a time, resume checks its config."""
import json
import os
import socket

import jax
import pytest

from urbanvla_jax.runs import run_dir
from urbanvla_jax.train import __main__ as train_main
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, sft


def tiny(steps: int = 2, **extra):
    config = config_lib.load_config("sft.py:tiny")
    overrides = {"steps": steps, "log_every": 1, "checkpoint_every": steps, "eval.at_end": False,
                 "mesh.data": 1, "loss.videoqa_ratio": 0.0, "batch_size": 2, **extra}
    return config_lib.apply_overrides(config, [(k, str(v)) for k, v in overrides.items()])


def _train(config, workdir, data):
    return loop.train(config, workdir, sft.make_task(config, make_data=data), progress=False,
                      devices=jax.devices()[:1])


def test_a_folder_that_is_not_a_run_is_refused_and_left_intact(tmp_path, make_synthetic_data):
    foreign = tmp_path / "hf_weights"
    foreign.mkdir()
    (foreign / "config.json").write_text('{"architectures": ["Qwen2ForCausalLM"]}')
    with pytest.raises(ValueError, match="is not empty and holds no run of this project"):
        _train(tiny(), foreign, make_synthetic_data("tiny", 2, 0))
    assert sorted(p.name for p in foreign.iterdir()) == ["config.json"]
    assert json.loads((foreign / "config.json").read_text()) == {"architectures": ["Qwen2ForCausalLM"]}


@pytest.mark.parametrize("key, value", [("log_every", 0), ("checkpoint_every", 0), ("steps", -5),
                                        ("batch_size", -4), ("model.dtype", "float17")])
def test_bad_config_values_name_the_key_before_any_compute(tmp_path, capsys, key, value):
    with pytest.raises(SystemExit):
        train_main.main(["--config", "configs/sft.py:tiny", "--workdir", str(tmp_path / "run"),
                         f"--config.{key}={value}"])
    assert f"config.{key}: expected" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()
    with pytest.raises(ValueError, match=rf"config\.{key}: expected"):
        config_lib.validate(tiny(**{key: value}))


def test_one_trainer_per_workdir_and_stale_locks_are_taken_over(tmp_path, make_synthetic_data):
    workdir = tmp_path / "run"
    workdir.mkdir()
    with run_dir.RunLock(workdir):
        with pytest.raises(ValueError, match=rf"is in use by pid {os.getpid()} on host"):
            _train(tiny(), workdir, make_synthetic_data("tiny", 2, 0))
    assert not (workdir / "checkpoints").exists() and not (workdir / run_dir.LOCK).exists()
    # A lock left by a process that is gone (same host, no such pid) is stale: taken over.
    (workdir / run_dir.LOCK).write_text(json.dumps({"pid": 2**22 + 12345, "host": socket.gethostname(), "since": "x"}))
    with run_dir.RunLock(workdir):
        assert json.loads((workdir / run_dir.LOCK).read_text())["pid"] == os.getpid()
    # One held on another host cannot be judged from here: refused.
    (workdir / run_dir.LOCK).write_text(json.dumps({"pid": 1, "host": "robot-7", "since": "x"}))
    with pytest.raises(ValueError, match="in use by pid 1 on host robot-7"):
        run_dir.RunLock(workdir).acquire()


def test_resume_refuses_changed_hyperparameters_and_accepts_more_steps(tmp_path, make_synthetic_data):
    workdir = tmp_path / "run"
    data = make_synthetic_data("tiny", 2, 0)
    _train(tiny(2), workdir, data)
    stored = (workdir / "config.json").read_text()
    changed = tiny(3, **{"optimizer.learning_rate": 0.5})
    with pytest.raises(ValueError, match=r"optimizer.learning_rate: stored 0.003, now 0.5"):
        _train(changed, workdir, data)
    assert (workdir / "config.json").read_text() == stored            # nothing rewritten
    assert _train(tiny(3), workdir, data)["step"] == 3                 # steps may change
