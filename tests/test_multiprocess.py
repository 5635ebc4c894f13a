"""Training with several JAX processes (``launch/local_multiprocess.sh``: gloo over localhost), the
code path of a pod, against one process with as many devices."""
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from urbanvla_jax.data import pipeline
from urbanvla_jax.parallel.distributed import DEFAULT_HEARTBEAT_S, HEARTBEAT_ENV
from urbanvla_jax.policy.checkpoint import read_record
from urbanvla_jax.train import config as config_lib
from urbanvla_jax.train import datasets, loop, recipe

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / "launch" / "local_multiprocess.sh"
# tiny on a (data 2, fsdp 2, tensor 2) mesh: 8 devices, as one process of 8 or two of 4; one
# PointNav episode and no VideoQA keep the collection and the compilation short (the VideoQA
# stream is sharded the same way: tests/data/test_pipeline.py).
OVERRIDES = ["--config.mesh.data=2", "--config.mesh.fsdp=2", "--config.mesh.tensor=2", "--config.batch_size=16",
             "--config.eval.at_end=False", "--config.data.episodes.socialnav=0", "--config.loss.videoqa_ratio=0",
             "--config.data.noisy_episodes.pointnav=0", "--config.data.noisy_episodes.socialnav=0"]


def _args(workdir, cache, *extra):
    return ["--config", "configs/sft.py:tiny", "--workdir", str(workdir), "--no-progress",
            f"--config.data.cache_dir={cache}", *OVERRIDES, *extra]


def _env(**extra):
    """The environment of a run: CPU devices, no coordinator of an outer run, the launcher's
    ``PYTHON`` the interpreter running the tests (not whichever ``python`` is on PATH), and a
    heartbeat timeout a loaded 2-core machine's compiles stay within (30 s did not, once)."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("JAX_COORDINATOR")}
    return {**env, "JAX_PLATFORMS": "cpu", "PYTHON": sys.executable, HEARTBEAT_ENV: "120", **extra}


def one_process(workdir, cache, *extra, timeout=400, devices=8):
    env = _env(XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
    run = subprocess.run([sys.executable, "-m", "urbanvla_jax.train", *_args(workdir, cache, *extra)], cwd=ROOT,
                         env=env, capture_output=True, text=True, timeout=timeout)
    assert run.returncode == 0, run.stderr[-3000:]
    return run


def two_processes(workdir, cache, logs, *extra, timeout=400, devices_per_process=4):
    run = subprocess.run(["bash", str(LAUNCH), "2", *_args(workdir, cache, *extra)], cwd=ROOT,
                         env=_env(LOG_DIR=str(logs), DEVICES_PER_PROCESS=str(devices_per_process)),
                         capture_output=True, text=True, timeout=timeout)
    assert run.returncode == 0, (run.stderr[-3000:], [(logs / f"process_{i}.log").read_text()[-2000:] for i in (0, 1)])
    return run


def test_the_launcher_refuses_a_batch_that_does_not_split_before_collecting(tmp_path):
    """``launch/local_multiprocess.sh 2 --config configs/sft.py:tiny`` (2 processes of 4 devices, batch 4):
    refused, naming batch_size, the VideoQA ratio and the process count, before any dataset is collected."""
    workdir, cache, logs = tmp_path / "run", tmp_path / "cache", tmp_path / "logs"
    run = subprocess.run(["bash", str(LAUNCH), "2", "--config", "configs/sft.py:tiny", "--workdir", str(workdir),
                          "--no-progress", f"--config.data.cache_dir={cache}"], cwd=ROOT, env=_env(LOG_DIR=str(logs)),
                         capture_output=True, text=True, timeout=300)
    assert run.returncode == 2, run.stderr[-3000:]
    for i in (0, 1):
        assert ("batch_size 4 with loss.videoqa_ratio 0.25 over 8 data-parallel devices (mesh data x fsdp) in 2 JAX "
                "processes: expected a batch_size divisible by the data-parallel size 8") in \
            (logs / f"process_{i}.log").read_text()
    assert not workdir.exists() and not cache.exists()


def losses(workdir) -> list[float]:
    rows = loop.read_metrics(workdir)
    assert [r["step"] for r in rows] == list(range(1, len(rows) + 1))     # one writer, no duplicate rows
    return [r["loss"] for r in rows]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """(root, cache): a 2-process run (it collects the datasets: process 0 first) and a 1-process run
    of the same config, 6 steps, checkpoints at 3 and 6."""
    root = tmp_path_factory.mktemp("multiprocess")
    cache = root / "cache"
    two_processes(root / "two", cache, root / "logs_two")
    one_process(root / "one", cache)
    return root, cache


def test_two_processes_of_four_devices_train_like_one_of_eight(runs):
    root, _ = runs
    # the same global batches row for row; the gradient all-reduce sums in another order (gloo
    # across the processes): equal to float32 rounding (measured: at most 1 ulp, 9.5e-7)
    np.testing.assert_allclose(losses(root / "two"), losses(root / "one"), rtol=1e-7, atol=1e-6)
    # process 0 alone wrote the run's files; both wrote their data positions into the checkpoints
    assert (root / "two" / "run.json").exists() and (root / "two" / "curves.png").exists()
    assert sorted(p.name for p in (root / "two" / "checkpoints" / "6" / "data").glob("process_*")) == [
        "process_0-of-2.json", "process_1-of-2.json"]
    assert "Traceback" not in (root / "logs_two" / "process_1.log").read_text()


def test_the_two_processes_read_disjoint_halves_of_each_global_batch(runs):
    root, cache = runs
    config = config_lib.from_json((root / "two" / "config.json").read_text())
    model = recipe.model_config(config)
    record, _ = read_record(root / "two")
    navigation, videoqa = datasets.ensure_sft_datasets(config, model)          # cached by the runs
    pipe = recipe.pipeline_config(config, record.inputs, navigation, videoqa, tokenizer_json=record.tokenizer_json)

    def rows(shard, batches=2):
        it = iter(pipeline.make_pipeline(pipe, shard=shard))
        return [[hash((b["images"][i].tobytes(), b["tokens"][i].tobytes())) for i in range(len(b["images"]))]
                for b in (next(it) for _ in range(batches))]

    first, second, whole = rows((0, 2)), rows((1, 2)), rows((0, 1))
    assert len(whole[0]) == 16
    for a, b, w in zip(first, second, whole):
        # process 0 reads rows 0-7 of each global batch, process 1 rows 8-15: side by side, the
        # one-process batch row for row, so no stream position is read twice or skipped (the
        # samples themselves may repeat: one 12-step episode feeds batches of 16)
        assert len(a) == len(b) == len(w) // 2 and a + b == w


def _resume_from_3(source, target):
    shutil.copytree(source, target)
    shutil.rmtree(target / "checkpoints" / "6")


def _data_positions(workdir, step) -> dict[str, list]:
    """Global samples read per stream (each process's ``next_index`` x the process count)."""
    files = sorted((Path(workdir) / "checkpoints" / str(step) / "data").glob("process_*-of-*.json"))
    count = int(files[0].stem.rsplit("-", 1)[1])

    def indices(node) -> list[int]:
        if isinstance(node, dict):
            found = []
            for key, value in node.items():
                found += [count * value] if key == "next_index" else indices(value)
            return found
        if isinstance(node, list):
            return [i for value in node for i in indices(value)]
        return []

    return {f.name.split("-")[0]: indices(json.loads(f.read_text())) for f in files}


@pytest.mark.slow
def test_checkpoints_resume_onto_another_process_count(runs):
    root, cache = runs
    _resume_from_3(root / "two", root / "two_then_one")
    run = one_process(root / "two_then_one", cache)
    assert "written by 2 processes, resumed by 1" in run.stderr
    _resume_from_3(root / "one", root / "one_then_two")
    two_processes(root / "one_then_two", cache, root / "logs_one_then_two")
    assert "written by 1 processes, resumed by 2" in (root / "logs_one_then_two" / "process_0.log").read_text()
    for resumed, writer in (("two_then_one", "two"), ("one_then_two", "one")):
        # The same samples, row for row: the data positions at the end are the uninterrupted run's.
        assert _data_positions(root / resumed, 6)["process_0"] == _data_positions(root / writer, 6)["process_0"]
        assert losses(root / resumed)[:3] == losses(root / writer)[:3]
        # Steps 4-6 ran in the other layout: its all-reduces of 4 terms sum in another order (gloo
        # across processes, XLA's within one), so they agree to float32 rounding, not bit for bit
        # (2-term sums do: test_two_device_data_parallel_resumes_across_process_counts_bit_for_bit).
        np.testing.assert_allclose(losses(root / resumed)[3:], losses(root / writer)[3:], rtol=1e-7, atol=1e-6)


# Data parallelism over 2 devices: every cross-device sum has two terms, and a + b == b + a
# exactly, so the layout (gloo across 2 processes or XLA within 1) cannot change a bit.
DATA_PARALLEL = ("--config.mesh.data=2", "--config.mesh.fsdp=1", "--config.mesh.tensor=1")


@pytest.mark.slow
def test_two_device_data_parallel_resumes_across_process_counts_bit_for_bit(runs, tmp_path):
    _, cache = runs
    two_processes(tmp_path / "two", cache, tmp_path / "logs", *DATA_PARALLEL, devices_per_process=1)
    one_process(tmp_path / "one", cache, *DATA_PARALLEL, devices=2)
    assert losses(tmp_path / "two") == losses(tmp_path / "one")
    _resume_from_3(tmp_path / "two", tmp_path / "two_then_one")
    assert "written by 2 processes, resumed by 1" in one_process(
        tmp_path / "two_then_one", cache, *DATA_PARALLEL, devices=2).stderr
    _resume_from_3(tmp_path / "one", tmp_path / "one_then_two")
    two_processes(tmp_path / "one_then_two", cache, tmp_path / "logs_resumed", *DATA_PARALLEL, devices_per_process=1)
    for resumed, writer in (("two_then_one", "two"), ("one_then_two", "one")):
        assert losses(tmp_path / resumed) == losses(tmp_path / writer)


@pytest.mark.slow
def test_a_dead_process_stops_the_other_and_the_run_resumes(runs, tmp_path):
    _, cache = runs
    workdir = tmp_path / "run"
    args = _args(workdir, cache, "--config.steps=5000", "--config.checkpoint_every=20")
    port = str(20000 + os.getpid() % 20000)
    procs = [subprocess.Popen([sys.executable, "-m", "urbanvla_jax.train", *args], cwd=ROOT, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL,
                              env=_env(XLA_FLAGS="--xla_force_host_platform_device_count=4", JAX_NUM_PROCESSES="2",
                                       JAX_PROCESS_ID=str(i), JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                                       **{HEARTBEAT_ENV: str(DEFAULT_HEARTBEAT_S)}))   # the death is what is timed
             for i in range(2)]
    try:
        deadline = time.monotonic() + 300
        while not (workdir / "checkpoints" / "40").is_dir():
            assert time.monotonic() < deadline and procs[0].poll() is None, "no checkpoint 40"
            time.sleep(1)
        procs[1].send_signal(signal.SIGKILL)
        killed = time.monotonic()
        code = procs[0].wait(timeout=90)
        assert code != 0 and time.monotonic() - killed < 60, (code, time.monotonic() - killed)
    finally:
        for p in procs:
            p.kill()
    last = max(int(p.name) for p in (workdir / "checkpoints").iterdir() if p.name.isdigit())
    run = two_processes(workdir, cache, tmp_path / "logs", "--config.steps=5000", "--config.checkpoint_every=20",
                        "--config.steps=" + str(last + 3), "--config.eval.at_end=True")
    assert f"resuming from {workdir / 'checkpoints' / str(last)} at step {last}" in run.stderr + \
        (tmp_path / "logs" / "process_0.log").read_text()
    assert len(losses(workdir)) == last + 3
    # the final evaluation ran once, in process 0's single-process child
    evaluation = json.loads((workdir / "evaluation.json").read_text())
    assert list(evaluation) == ["sft/pointnav/test/app"] and evaluation["sft/pointnav/test/app"]["episodes"] == 1
    assert "sft/pointnav/test/app" not in (tmp_path / "logs" / "process_1.log").read_text()
