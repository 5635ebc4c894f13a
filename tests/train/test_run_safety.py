"""A run directory is the run's: foreign folders refused, one trainer at a time, resume checks its config."""
import json
import logging
import os
import re
import socket
from pathlib import Path

import jax
import numpy as np
import pytest

from urbanvla_jax.data import collect
from urbanvla_jax.runs import checkpointer as checkpointer_lib
from urbanvla_jax.runs import run_dir
from urbanvla_jax.train import __main__ as train_main
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import loop, sft


def tiny(steps: int = 2, **extra):
    config = config_lib.load_config("sft.py:tiny")
    overrides = {"steps": steps, "log_every": 1, "checkpoint_every": steps, "eval.at_end": False,
                 "mesh.data": 1, "loss.videoqa_ratio": 0.0, "batch_size": 2, **extra}
    return config_lib.apply_overrides(config, [(k, str(v)) for k, v in overrides.items()])


def _train(config, workdir, data, **kwargs):
    return loop.train(config, workdir, sft.make_task(config, make_data=data), progress=False,
                      devices=jax.devices()[:1], **kwargs)


def _counted(data, calls: list):
    """``data`` that records each time the run makes its data (the start of its compute)."""
    def make():
        calls.append(1)
        return data()
    return make


def _garble(step_dir: Path) -> None:
    """Flips 8 bytes in the middle of the largest data file of a checkpoint's state."""
    target = max((f for f in (step_dir / "state").rglob("*") if f.is_file()), key=lambda f: f.stat().st_size)
    data = bytearray(target.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 8] = bytes(b ^ 0xFF for b in data[middle:middle + 8])
    target.write_bytes(bytes(data))


def test_a_folder_that_is_not_a_run_is_refused_and_left_intact(tmp_path, make_synthetic_data):
    foreign = tmp_path / "hf_weights"
    foreign.mkdir()
    (foreign / "config.json").write_text('{"architectures": ["Qwen2ForCausalLM"]}')
    with pytest.raises(ValueError, match="is not empty and holds no run of this project"):
        _train(tiny(), foreign, make_synthetic_data("tiny", 2, 0))
    assert sorted(p.name for p in foreign.iterdir()) == ["config.json"]
    assert json.loads((foreign / "config.json").read_text()) == {"architectures": ["Qwen2ForCausalLM"]}


@pytest.mark.parametrize("key, value", [("log_every", 0), ("checkpoint_every", 0), ("steps", -5),
                                        ("batch_size", -4), ("model.dtype", "float17"),
                                        ("max_consecutive_skipped", 0)])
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


def test_a_workdir_whose_checkpoints_were_all_moved_aside_refuses_until_restarted(tmp_path, make_synthetic_data):
    workdir, data, calls = tmp_path / "run", make_synthetic_data("tiny", 2, 0), []
    config = tiny(2, checkpoint_every=1)
    _train(config, workdir, data)
    first = loop.read_metrics(workdir)
    log = (workdir / "metrics.jsonl").read_bytes()
    for step in (1, 2):
        _garble(workdir / "checkpoints" / str(step))
    with pytest.raises(ValueError, match=r"none of the checkpoints \[1, 2\] is readable"):
        _train(config, workdir, _counted(data, calls))
    assert sorted(p.name.split("-")[0] for p in (workdir / "checkpoints_damaged").iterdir()) == ["1", "2"]
    for _ in range(2):                                      # a requeue, and the one after it
        with pytest.raises(ValueError, match=r"every checkpoint of this run was moved to \S*checkpoints_damaged .*"
                                             r"pass --restart-after-damage to train from step 0"):
            _train(config, workdir, _counted(data, calls))
    assert calls == [] and (workdir / "metrics.jsonl").read_bytes() == log
    assert "--restart-after-damage" in train_main._parser().format_help()
    assert train_main._parser().parse_args(["--config", "x", "--restart-after-damage"]).restart_after_damage

    assert _train(config, workdir, data, restart_after_damage=True)["step"] == 2
    assert (workdir / "metrics.jsonl").read_bytes().startswith(log)          # appended to, never replaced
    assert loop.read_metrics(workdir) == first                              # the same run again, from step 0
    assert loop.finished_steps(workdir) == [1, 2]
    assert len(list((workdir / "checkpoints_damaged").glob("[12]-*"))) == 2  # kept
    assert _train(tiny(3, checkpoint_every=1), workdir, data)["step"] == 3  # the restart is not asked again


def test_the_resume_check_compares_the_config_of_the_checkpoint_it_restores(tmp_path, make_synthetic_data):
    workdir, data, calls = tmp_path / "run", make_synthetic_data("tiny", 2, 0), []
    _train(tiny(2, checkpoint_every=1), workdir, data)
    first = loop.read_metrics(workdir)
    stored = workdir / "checkpoints" / "2" / "config" / "metadata"
    edited = {**json.loads(stored.read_text()), "batch_size": 3}
    stored.write_text(json.dumps(edited))
    # Checkpoint 2 fails its digest and is moved aside; checkpoint 1, the one resumed, was trained with 2.
    with pytest.raises(ValueError, match=r"resuming checkpoint 1 with another config \(batch_size: stored 2, now 3\)"):
        _train(tiny(3, checkpoint_every=1, batch_size=3), workdir, _counted(data, calls))
    assert calls == []
    assert [p.name.split("-")[0] for p in (workdir / "checkpoints_damaged").iterdir()] == ["2"]
    assert _train(tiny(3, checkpoint_every=1), workdir, data)["step"] == 3
    # Step 2 redone from checkpoint 1: the same loss (its learning rate follows the new `steps`).
    assert [r["loss"] for r in loop.read_metrics(workdir)[:2]] == [r["loss"] for r in first]
    assert loop.finished_steps(workdir) == [1, 2, 3]


def test_consecutive_skipped_steps_stop_the_run_and_keep_the_last_good_checkpoint(tmp_path, make_synthetic_data):
    workdir = tmp_path / "run"
    config = tiny(8, checkpoint_every=2, max_consecutive_skipped=3)
    # Samples 4 and later have NaN targets: steps 3 on (2 samples a step) have NaN losses.
    with pytest.raises(loop.SkippedStepsError, match=r"steps 3-5: 3 steps in a row were skipped .*not finite.*"
                                                     r"checkpoint 2 stays the latest"):
        _train(config, workdir, make_synthetic_data("tiny", 2, 0, nan_from=4))
    assert loop.finished_steps(workdir) == [2]                  # step 4 (steps 3-4 skipped) is not saved
    rows = loop.read_metrics(workdir)
    assert [r["skipped"] for r in rows] == [0, 0, 1, 2, 3]
    assert np.isfinite([r["loss"] for r in rows[:2]]).all() and np.isnan([r["loss"] for r in rows[2:]]).all()
    # The latest checkpoint is a good one: with sound data the run goes on from it.
    assert _train(tiny(4, checkpoint_every=2, max_consecutive_skipped=3), workdir,
                  make_synthetic_data("tiny", 2, 0))["step"] == 4
    assert [r["skipped"] for r in loop.read_metrics(workdir)] == [0, 0, 0, 0]


def test_a_run_whose_every_step_is_skipped_fails_and_saves_nothing(tmp_path, make_synthetic_data):
    workdir = tmp_path / "run"
    with pytest.raises(loop.SkippedStepsError, match=r"steps 1-2: every step of the run was skipped.*"
                                                     r"no checkpoint was written"):
        _train(tiny(2), workdir, make_synthetic_data("tiny", 2, 0, nan_from=0))
    assert loop.finished_steps(workdir) == []


def test_a_later_invocation_s_rows_supersede_those_of_its_steps_and_later():
    rows = [{"step": s, "loss": float(s)} for s in (3, 6, 9)] + [{"step": s, "loss": -float(s)} for s in (5, 6)]
    assert loop.current_rows(rows) == [{"step": 3, "loss": 3.0}, {"step": 5, "loss": -5.0}, {"step": 6, "loss": -6.0}]
    assert loop.current_rows(rows + [{"step": 1, "loss": 0.5}]) == [{"step": 1, "loss": 0.5}]


def test_a_resume_over_a_checkpoint_without_its_digest_falls_back_and_never_blesses_it(tmp_path, caplog,
                                                                                      make_synthetic_data):
    workdir, data = tmp_path / "run", make_synthetic_data("tiny", 2, 0)
    _train(tiny(2, checkpoint_every=1), workdir, data)
    first = loop.read_metrics(workdir)
    (workdir / "checkpoints" / "2" / checkpointer_lib.DIGEST).unlink()
    _garble(workdir / "checkpoints" / "2")
    with caplog.at_level(logging.WARNING):
        assert _train(tiny(3, checkpoint_every=1), workdir, data)["step"] == 3
    assert f"{workdir.resolve() / 'checkpoints' / '2'} has no digest" in caplog.text
    assert f"resuming from {workdir.resolve() / 'checkpoints' / '1'} at step 1" in caplog.text
    (moved,) = (workdir / "checkpoints_damaged").iterdir()
    assert moved.name.startswith("2-") and not (moved / checkpointer_lib.DIGEST).exists()
    rows = loop.read_metrics(workdir)
    assert [r["loss"] for r in rows[:2]] == [r["loss"] for r in first] and [r["skipped"] for r in rows] == [0, 0, 0]
    for step in (1, 2, 3):                             # step 2 trained again, with a digest of its own
        step_dir = workdir / "checkpoints" / str(step)
        assert checkpointer_lib.saved_digest(step_dir) == checkpointer_lib.step_digest(step_dir)
