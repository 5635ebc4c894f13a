"""A run directory is the run's: foreign folders refused, one trainer at a time, resume checks its config."""
import json
import os
import re
import socket

import jax
import pytest

from urbanvla_jax.data import collect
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


# (override, message): each refused before the workdir is marked or a dataset folder is made.
REFUSED = [
    ("optimizer.learning_rate=inf", "config.optimizer.learning_rate: expected a finite number > 0, got inf"),
    ("optimizer.learning_rate=nan", "config.optimizer.learning_rate: expected a finite number > 0, got nan"),
    ("optimizer.learning_rate=0", "config.optimizer.learning_rate: expected a finite number > 0, got 0.0"),
    ("optimizer.learning_rate=-0.001", "config.optimizer.learning_rate: expected a finite number > 0, got -0.001"),
    ("optimizer.b2=1.0", "config.optimizer.b2: expected a finite number in [0, 1), got 1.0"),
    ("optimizer.eps=0", "config.optimizer.eps: expected a finite number > 0, got 0.0"),
    ("optimizer.clip_norm=inf", "config.optimizer.clip_norm: expected a finite number > 0, got inf"),
    ("optimizer.weight_decay=-0.01", "config.optimizer.weight_decay: expected a finite number >= 0, got -0.01"),
    ("optimizer.end_lr_ratio=2", "config.optimizer.end_lr_ratio: expected a finite number in [0, 1], got 2.0"),
    ("optimizer.warmup_steps=-1", "config.optimizer.warmup_steps: expected an integer >= 0, got -1"),
    ("optimizer.lr_multipliers=(('^llm/', -1.0),)", "config.optimizer.lr_multipliers: expected a tuple of "
     "(regex, multiplier >= 0) pairs, got ('^llm/', -1.0)"),
    ("loss.beta=-1", "config.loss.beta: expected a finite number >= 0, got -1.0"),
    ("loss.videoqa_ratio=1.5", "config.loss.videoqa_ratio: expected a finite number in [0, 1), got 1.5"),
    ("data.episodes.pointnav=-1", "config.data.episodes.pointnav: expected an integer >= 0 (episodes), got -1"),
    ("data.route_noise=bogus", "config.data.route_noise: expected one of ('sim', 'app'), got 'bogus'"),
    ("data.htl_probability=5", "config.data.htl_probability: expected a finite number in [0, 1], got 5.0"),
    ("data.drift.prob=-0.5", "config.data.drift.prob: expected a finite number in [0, 1], got -0.5"),
    ("mesh.fsdp=0", "config.mesh.fsdp: expected an integer >= 1, or -1 (the remaining devices), got 0"),
    ("eval.route_noise=('sim', 'gps')", "config.eval.route_noise: expected a non-empty tuple of names from "
     "('sim', 'app'), got ('sim', 'gps')"),
]


@pytest.mark.parametrize("override, message", REFUSED)
def test_refused_config_values_leave_no_workdir_and_no_dataset_folder(tmp_path, capsys, override, message):
    workdir, cache = tmp_path / "run", tmp_path / "cache"
    with pytest.raises(SystemExit) as exit_info:
        train_main.main(["--config", "configs/sft.py:tiny", "--workdir", str(workdir), "--no-progress",
                         f"--config.data.cache_dir={cache}", f"--config.{override}"])
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
    assert not workdir.exists() and not cache.exists()


@pytest.mark.parametrize("override", ["optimizer.learning_rate=inf", "loss.videoqa_ratio=1.5",
                                      "data.episodes.pointnav=-1", "data.route_noise=bogus", "data.htl_probability=5"])
def test_train_itself_refuses_them_before_collecting(tmp_path, override):
    """``loop.train`` with the task's own data (simulator datasets collected into the cache): the
    values are refused before the workdir is marked or a cache folder is made."""
    key, value = override.split("=")
    config = tiny(**{key: value, "data.cache_dir": tmp_path / "cache"})
    with pytest.raises(ValueError, match=re.escape(dict(REFUSED)[override])):
        loop.train(config, tmp_path / "run", sft.make_task(config), progress=False, devices=jax.devices()[:1])
    assert not (tmp_path / "run").exists() and not (tmp_path / "cache").exists()


def test_an_sft_run_without_navigation_episodes_is_refused(tmp_path):
    counts = {f"data.{section}.{task}": 0 for section in ("episodes", "noisy_episodes", "drift_episodes")
              for task in ("pointnav", "socialnav")}
    with pytest.raises(ValueError, match=r"config.data.episodes: expected at least one task with episodes > 0"):
        config_lib.validate(tiny(**counts))
    config_lib.validate(tiny(**{**counts, "data.drift_episodes.socialnav": 1}))


class _CollectionStartedError(Exception):
    """Raised by the stand-in progress bar: the run reached its first dataset collection."""


@pytest.mark.parametrize("config, first", [("sft.py:tiny", "collect pointnav/train"),
                                           ("rft.py:tiny", "collect socialnav/train")])
def test_no_progress_silences_the_collection_bars(tmp_path, monkeypatch, config, first):
    bars = []

    def bar(*args, **kwargs):
        bars.append((kwargs.get("desc"), kwargs.get("disable")))
        raise _CollectionStartedError

    monkeypatch.setattr(collect, "tqdm", bar)
    argv = ["--config", f"configs/{config}", "--config.batch_size=8", f"--config.data.cache_dir={tmp_path / 'cache'}"]
    for flags, workdir in (([], "shown"), (["--no-progress"], "silent")):
        with pytest.raises(_CollectionStartedError):
            train_main.main([*argv, "--workdir", str(tmp_path / workdir), *flags])
    assert bars == [(first, False), (first, True)]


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
