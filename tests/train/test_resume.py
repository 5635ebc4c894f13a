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
