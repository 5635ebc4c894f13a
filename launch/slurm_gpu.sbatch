#!/usr/bin/env bash
# UrbanVLA training on a SLURM GPU cluster: one JAX process per SLURM task.
#
#   WORKDIR=/shared/runs/navfom7b sbatch launch/slurm_gpu.sbatch [train args...]
#
# Variables: WORKDIR (required: a directory every node sees), CONFIG (default
# configs/sft.py:navfom7b), PYTHON (default python: the environment with the package installed),
# PORT (coordinator port on the first node, default 29500), URBANVLA_HEARTBEAT_S (seconds before
# the others stop when a process dies, default 30).
# The #SBATCH lines below ask for 2 nodes x 8 GPUs, one task (process) per GPU. For one process per
# node instead: --ntasks-per-node=1 and --gpus-per-node=8 in place of --gpus-per-task=1.
#SBATCH --job-name=urbanvla
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=8
#SBATCH --gpus-per-task=1
#SBATCH --cpus-per-task=8
#SBATCH --time=24:00:00
#SBATCH --output=%x-%j.out
set -euo pipefail

: "${WORKDIR:?set WORKDIR to a run directory on a filesystem every node sees}"
: "${SLURM_JOB_NODELIST:?run this with sbatch (no SLURM job here)}"
config=${CONFIG:-configs/sft.py:navfom7b}
python=${PYTHON:-python}
port=${PORT:-29500}
# (all of the list is read: `| head -n 1` would end scontrol with SIGPIPE, failing under pipefail)
mapfile -t hosts < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
coordinator=${hosts[0]:?no hosts in SLURM_JOB_NODELIST=$SLURM_JOB_NODELIST}

# Each task learns its process id from SLURM; a task that fails ends the job (--kill-on-bad-exit).
# shellcheck disable=SC2016  # $SLURM_* are expanded by each task, not here
srun --kill-on-bad-exit=1 bash -c \
  'JAX_COORDINATOR_ADDRESS="$0" JAX_NUM_PROCESSES="$SLURM_NTASKS" JAX_PROCESS_ID="$SLURM_PROCID" exec "$@"' \
  "$coordinator:$port" "$python" -m urbanvla_jax.train --config "$config" --workdir "$WORKDIR" --no-progress "$@"
