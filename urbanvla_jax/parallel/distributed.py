"""Multi-process start-up and the few things only one process does.

A pod runs one JAX process per host (TPU) or per GPU/node (SLURM); ``launch/`` starts them. Every
process runs the same program; ``maybe_initialize`` connects them before any JAX computation:

* ``JAX_COORDINATOR_ADDRESS`` (host:port of process 0), ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``:
  set by ``launch/local_multiprocess.sh`` and ``launch/slurm_gpu.sbatch``;
* otherwise a SLURM job, or (with ``URBANVLA_DISTRIBUTED=1``, set by ``launch/tpu_pod.sh``) a
  TPU VM slice, is detected by JAX itself.

On CPU the processes' collectives go over gloo. ``URBANVLA_HEARTBEAT_S`` (default 30) bounds how
long the others wait for a process that died: past it, the coordination service fails them, so a
pod never hangs on a lost worker.
"""
from __future__ import annotations

import os

import jax
from jax.experimental import multihost_utils

_CLUSTER_VARS = ("JAX_COORDINATOR_ADDRESS", "SLURM_JOB_ID", "TPU_WORKER_HOSTNAMES", "URBANVLA_DISTRIBUTED")
HEARTBEAT_ENV = "URBANVLA_HEARTBEAT_S"
DEFAULT_HEARTBEAT_S = 30


def _int_env(name: str) -> int | None:
    value = os.environ.get(name, "")
    if not value:
        return None
    try:
        return int(value)
    except ValueError:
        raise ValueError(f"${name}: expected an integer, got {value!r}") from None


def maybe_initialize() -> bool:
    """Calls ``jax.distributed.initialize`` when the environment names a cluster of several processes.

    Returns True when it initialised a multi-process run, False for a single process (nothing to
    do). Call once at program start, before any JAX computation.
    """
    if not any(os.environ.get(v) for v in _CLUSTER_VARS):
        return False
    if _int_env("JAX_NUM_PROCESSES") == 1 and not os.environ.get("JAX_COORDINATOR_ADDRESS"):
        return False
    heartbeat = _int_env(HEARTBEAT_ENV) or DEFAULT_HEARTBEAT_S
    if os.environ.get("JAX_PLATFORMS", "") == "cpu":
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    kwargs = {}
    if os.environ.get("JAX_COORDINATOR_ADDRESS"):
        for name, key in (("JAX_NUM_PROCESSES", "num_processes"), ("JAX_PROCESS_ID", "process_id")):
            if _int_env(name) is None:
                raise ValueError(f"${name}: must be set with $JAX_COORDINATOR_ADDRESS")
            kwargs[key] = _int_env(name)
        kwargs["coordinator_address"] = os.environ["JAX_COORDINATOR_ADDRESS"]
    jax.distributed.initialize(heartbeat_timeout_seconds=heartbeat, **kwargs)
    return True


def is_primary() -> bool:
    """Whether this is process 0: the one that writes logs, plots, run files and evaluates."""
    return jax.process_index() == 0


def barrier(name: str) -> None:
    """All processes wait here for each other (nothing to do with one process)."""
    if jax.process_count() > 1:
        multihost_utils.sync_global_devices(name)


def primary_first(make):
    """``make()`` on process 0, then on the others once it is done: what the first process builds
    on a shared disk (collected datasets) the others find there instead of racing to write it."""
    if jax.process_count() == 1:
        return make()
    if is_primary():
        result = make()
        barrier("primary_first")
        return result
    barrier("primary_first")
    return make()


def single_process_env() -> dict[str, str]:
    """This process's environment without the cluster variables: a child process started with it
    is a JAX program of its own (the final evaluation)."""
    cluster = {*_CLUSTER_VARS, "JAX_NUM_PROCESSES", "JAX_PROCESS_ID"}
    return {k: v for k, v in os.environ.items() if k not in cluster and not k.startswith(("SLURM_", "TPU_"))}
