"""Kill-and-resume: a run SIGKILLed mid-training and restarted logs bitwise the same losses."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

HERE = Path(__file__).resolve().parent
STEPS = 8

SCRIPT = f"""
import sys
sys.path.insert(0, {str(HERE)!r})
from conftest import synthetic_data
from urbanvla_jax.train import config as config_lib, loop, sft
config = config_lib.load_config("sft.py:tiny")
config_lib.apply_overrides(config, [
    ("steps", "{STEPS}"), ("log_every", "1"), ("checkpoint_every", "2"), ("eval.at_end", "false"),
    ("loss.videoqa_ratio", "0.0"), ("batch_size", "2"),
])
task = sft.make_task(config, make_data=synthetic_data("tiny", 2, 0, delay_s=float(sys.argv[2])))
loop.train(config, sys.argv[1], task, progress=False)
"""


# The command line of a run, with the synthetic data in place of the simulator datasets.
COMMAND_LINE = f"""
import functools
import sys
sys.path.insert(0, {str(HERE)!r})
from conftest import synthetic_data
from urbanvla_jax.train import __main__ as train_main, sft
sft.make_task = functools.partial(sft.make_task, make_data=synthetic_data("tiny", 2, 0, delay_s=0.3))
sys.exit(train_main.main(sys.argv[1:]))
"""


def _env(cache: Path) -> dict:
    env = dict(os.environ)
    # One CPU device, XLA's lowest backend optimisation (this checks values, not speed; all
    # runs use the same flags), and a shared compilation cache so later runs skip the compile.
    flags = [f for f in env.get("XLA_FLAGS", "").split() if "device_count" not in f]
    env["XLA_FLAGS"] = " ".join(flags + ["--xla_backend_optimization_level=0"])
    env.update(JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(cache),
               JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="0")
    return env


def _run(workdir: Path, env: dict, delay_s: float = 0.0) -> None:
    subprocess.run([sys.executable, "-c", SCRIPT, str(workdir), str(delay_s)], env=env, check=True,
                   timeout=600, capture_output=True)


def _losses(workdir: Path) -> dict[int, float]:
    rows = [json.loads(line) for line in (workdir / "metrics.jsonl").read_text().splitlines() if line]
    return {r["step"]: r["loss"] for r in rows}


def test_sigkill_then_resume_gives_the_same_losses(tmp_path):
    env = _env(tmp_path / "jax_cache")
    _run(tmp_path / "full", env)
    full = _losses(tmp_path / "full")
    assert sorted(full) == list(range(1, STEPS + 1))

    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(killed), "0.4"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = killed / "metrics.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if metrics.exists() and len(metrics.read_text().splitlines()) >= 5:
            break
        time.sleep(0.05)
    if proc.poll() is not None:
        pytest.fail(f"training ended (rc={proc.returncode}) before it could be killed")
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    interrupted = _losses(killed)
    assert 5 <= max(interrupted) < STEPS
    assert any((killed / "checkpoints").iterdir())

    _run(killed, env)
    resumed = _losses(killed)
    assert resumed == full          # bitwise: float32 losses round-trip exactly through JSON


def _kill_at_step(workdir: Path, env: dict, step: int) -> None:
    """Starts the run and SIGKILLs it once it has logged ``step`` (or at once, if it already has)."""
    proc = subprocess.Popen([sys.executable, "-c", SCRIPT, str(workdir), "0.3"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = workdir / "metrics.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if metrics.exists() and max(_losses(workdir), default=0) >= step:
            break
        time.sleep(0.02)
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()


@pytest.mark.slow
def test_random_kills_and_bit_flips_end_in_the_uninterrupted_losses(tmp_path):
    import numpy as np

    env = _env(tmp_path / "jax_cache")
    _run(tmp_path / "full", env)
    full = _losses(tmp_path / "full")
    rng = np.random.default_rng(2026)
    workdir = tmp_path / "faulty"
    for step in rng.integers(1, STEPS, size=5):          # checkpoints every 2 steps: some kills land in a save
        _kill_at_step(workdir, env, int(step))
    _run(workdir, env)
    assert _losses(workdir) == full
    # A flipped bit in a random file of the newest checkpoint: moved aside, the run redoes its steps.
    newest = max(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    files = sorted(p for p in (workdir / "checkpoints" / str(newest)).rglob("*") if p.is_file())
    victim = files[int(rng.integers(len(files)))]
    data = bytearray(victim.read_bytes())
    data[int(rng.integers(len(data)))] ^= 1 << int(rng.integers(8))
    victim.write_bytes(bytes(data))
    _run(workdir, env)
    assert _losses(workdir) == full
    assert any(p.name.startswith(f"{newest}-") for p in (workdir / "checkpoints_damaged").iterdir())


def test_sigint_saves_a_checkpoint_then_exits_130(tmp_path):
    workdir = tmp_path / "run"
    args = ["--config", "configs/sft.py:tiny", "--workdir", str(workdir), "--no-progress", "--config.steps=50",
            "--config.log_every=1", "--config.checkpoint_every=100", "--config.eval.at_end=false",
            "--config.loss.videoqa_ratio=0.0", "--config.batch_size=2"]
    proc = subprocess.Popen([sys.executable, "-c", COMMAND_LINE, *args], env=_env(tmp_path / "jax_cache"),
                            cwd=HERE.parents[1], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    metrics = workdir / "metrics.jsonl"
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not (metrics.exists() and _losses(workdir)):
        time.sleep(0.05)
    if proc.poll() is not None:
        pytest.fail(f"training ended (rc={proc.returncode}) before it could be interrupted: {proc.stderr.read()}")
    os.kill(proc.pid, signal.SIGINT)
    out, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err[-3000:]
    # The clean stop: the step it stopped at is saved, and no step after it ran.
    stopped = json.loads(out)["step"]
    assert 1 <= stopped < 50 and max(_losses(workdir)) == stopped
    assert sorted(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit()) == [stopped]
    assert f"SIGINT: saved checkpoint {stopped}, stopping" in err
