"""launch/tpu_pod.sh and launch/slurm_gpu.sbatch with fake ``gcloud`` / ``srun`` / ``scontrol`` on
PATH: the commands they would run, checked; and every launch script is shellcheck-clean."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCH = ROOT / "launch"

# Records its arguments, one call per line (NUL-separated), and fails `describe` (no slice yet).
FAKE_GCLOUD = """#!/usr/bin/env bash
printf '%s\\0' "$@" >> "$FAKE_LOG"; printf '\\n' >> "$FAKE_LOG"
if [[ " $* " == *" describe "* ]]; then exit 1; fi
"""
FAKE_SCONTROL = """#!/usr/bin/env bash
[[ "$1 $2" == "show hostnames" ]] && printf 'gpu-node-07\\ngpu-node-08\\n'
"""
# Runs the task command once per task, as SLURM would, with that task's SLURM_PROCID.
FAKE_SRUN = """#!/usr/bin/env bash
printf '%s\\0' "$@" >> "$FAKE_LOG"; printf '\\n' >> "$FAKE_LOG"
while [[ "$1" == --* ]]; do shift; done
for ((task = 0; task < SLURM_NTASKS; task++)); do SLURM_PROCID=$task "$@" || exit $?; done
"""


def _fake_tools(tmp_path, **tools) -> dict:
    bin_dir = tmp_path / "bin"
    bin_dir.mkdir()
    for name, text in tools.items():
        (bin_dir / name).write_text(text)
        (bin_dir / name).chmod(0o755)
    return {**os.environ, "PATH": f"{bin_dir}:{os.environ['PATH']}", "FAKE_LOG": str(tmp_path / "calls.log")}


def _calls(tmp_path) -> list[list[str]]:
    lines = (tmp_path / "calls.log").read_text().split("\n")
    return [line.rstrip("\0").split("\0") for line in lines if line]


def test_tpu_pod_creates_installs_mounts_and_starts_the_same_command_on_every_worker(tmp_path):
    env = _fake_tools(tmp_path, gcloud=FAKE_GCLOUD)
    env.update(TPU_NAME="urbanvla-pod", ZONE="us-east5-a", BUCKET="my-runs")
    run = subprocess.run(["bash", str(LAUNCH / "tpu_pod.sh"), "--config.steps=100", "--config.seed=3"], env=env,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    calls = _calls(tmp_path)
    tpu = ["compute", "tpus", "tpu-vm"]
    assert calls[0] == [*tpu, "describe", "urbanvla-pod", "--zone", "us-east5-a"]
    assert calls[1] == [*tpu, "create", "urbanvla-pod", "--zone", "us-east5-a", "--accelerator-type", "v5p-64",
                        "--version", "v2-alpha-tpuv5"]
    assert calls[2][:4] == [*tpu, "scp"] and calls[2][5:] == ["urbanvla-pod:urbanvla_jax.tar.gz", "--zone",
                                                              "us-east5-a", "--worker=all"]
    install, train = calls[3], calls[4]
    assert install[:8] == [*tpu, "ssh", "urbanvla-pod", "--zone", "us-east5-a", "--worker=all"]
    assert "pip install -q -e \"$HOME/urbanvla_jax[tpu]\"" in install[-1]
    assert "gcsfuse --implicit-dirs -o allow_other my-runs /gcs/my-runs" in install[-1]
    assert train[:8] == install[:8] and train[8] == "--command"
    assert train[9] == ("cd ~/urbanvla_jax && URBANVLA_DISTRIBUTED=1 python -m urbanvla_jax.train --config "
                        "configs/sft.py:navfom7b --workdir /gcs/my-runs/runs/sft_navfom7b --no-progress "
                        "--config.steps=100 --config.seed=3")
    assert len(calls) == 5


def test_tpu_pod_reuses_an_existing_slice_and_names_missing_variables(tmp_path):
    env = _fake_tools(tmp_path, gcloud=FAKE_GCLOUD.replace("exit 1", "exit 0"))
    env.update(TPU_NAME="p", ZONE="z", BUCKET="b", ACCELERATOR_TYPE="v5litepod-256", CONFIG="configs/sft.py:small")
    run = subprocess.run(["bash", str(LAUNCH / "tpu_pod.sh")], env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert [c[3] for c in _calls(tmp_path)] == ["describe", "scp", "ssh", "ssh"]          # no create
    assert "--workdir /gcs/b/runs/sft_small" in _calls(tmp_path)[-1][-1]
    del env["BUCKET"]
    run = subprocess.run(["bash", str(LAUNCH / "tpu_pod.sh")], env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode != 0 and "BUCKET: set BUCKET" in run.stderr


def test_slurm_gives_each_task_its_process_id_and_the_first_node_as_coordinator(tmp_path):
    env = _fake_tools(tmp_path, srun=FAKE_SRUN, scontrol=FAKE_SCONTROL)
    printer = tmp_path / "bin" / "print-env-and-args"
    printer.write_text('#!/usr/bin/env bash\necho "$JAX_COORDINATOR_ADDRESS $JAX_NUM_PROCESSES $JAX_PROCESS_ID $*"\n')
    printer.chmod(0o755)
    env.update(WORKDIR="/shared/runs/x", SLURM_JOB_NODELIST="gpu-node-[07-08]", SLURM_JOB_ID="42", SLURM_NTASKS="2",
               PYTHON=str(printer))
    run = subprocess.run(["bash", str(LAUNCH / "slurm_gpu.sbatch"), "--config.steps=5"], env=env,
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert _calls(tmp_path)[0][0] == "--kill-on-bad-exit=1"
    train = ("-m urbanvla_jax.train --config configs/sft.py:navfom7b --workdir /shared/runs/x --no-progress "
             "--config.steps=5")
    assert run.stdout.splitlines() == [f"gpu-node-07:29500 2 0 {train}", f"gpu-node-07:29500 2 1 {train}"]
    del env["WORKDIR"]
    run = subprocess.run(["bash", str(LAUNCH / "slurm_gpu.sbatch")], env=env, capture_output=True, text=True,
                         timeout=60)
    assert run.returncode != 0 and "WORKDIR: set WORKDIR" in run.stderr


def _interpreter_env(**extra) -> dict:
    """The environment with the launchers' ``PYTHON`` the interpreter running these tests (a venv
    that is not activated has no ``python`` of its own on PATH)."""
    return {**os.environ, "PYTHON": sys.executable, **extra}


def test_local_launcher_rejects_a_bad_process_count():
    run = subprocess.run(["bash", str(LAUNCH / "local_multiprocess.sh"), "two"], env=_interpreter_env(),
                         capture_output=True, text=True, timeout=30)
    assert run.returncode == 2 and "usage:" in run.stderr


def test_local_launcher_runs_the_given_interpreter(tmp_path):
    run = subprocess.run(["bash", str(LAUNCH / "local_multiprocess.sh"), "1", "--help"], cwd=ROOT,
                         env=_interpreter_env(LOG_DIR=str(tmp_path / "logs")), capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0, run.stderr
    assert "usage: python -m urbanvla_jax.train" in (tmp_path / "logs" / "process_0.log").read_text()


@pytest.mark.skipif(shutil.which("shellcheck") is None, reason="shellcheck not installed")
def test_launch_scripts_are_shellcheck_clean():
    run = subprocess.run(["shellcheck", *sorted(str(p) for p in LAUNCH.iterdir())], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout
