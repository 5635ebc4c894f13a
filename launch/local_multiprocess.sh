#!/usr/bin/env bash
# N JAX processes of `python -m urbanvla_jax.train` on this machine: the code path of a pod.
#
#   launch/local_multiprocess.sh N [train args...]
#   launch/local_multiprocess.sh 2 --config configs/sft.py:tiny --workdir runs/tiny2
#
# Each process gets DEVICES_PER_PROCESS CPU devices (default 4) and talks to the others over gloo;
# process 0 coordinates on localhost:PORT (default: a free port). Process i's output goes to
# LOG_DIR/process_i.log (default: the current directory's launch_logs/) and, for process 0, also
# to this terminal. When one process fails, the others are stopped and the script exits with its
# exit code; rerunning the same command resumes from the last checkpoint.
set -euo pipefail

if [[ $# -lt 1 || ! "$1" =~ ^[1-9][0-9]*$ ]]; then
  echo "usage: $0 N [train args...]  (N: number of processes, >= 1)" >&2
  exit 2
fi
num_processes=$1
shift
devices=${DEVICES_PER_PROCESS:-4}
python=${PYTHON:-python}
log_dir=${LOG_DIR:-launch_logs}
port=${PORT:-$("$python" -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')}
mkdir -p "$log_dir"

pids=()
stop_all() {
  for pid in "${pids[@]}"; do kill "$pid" 2>/dev/null || true; done
}
trap 'stop_all; exit 130' INT TERM

# Any device count already in XLA_FLAGS is replaced by ours.
xla_flags="$(sed -E 's/--xla_force_host_platform_device_count=[0-9]+//g' <<< "${XLA_FLAGS:-}") --xla_force_host_platform_device_count=$devices"
for ((i = 0; i < num_processes; i++)); do
  JAX_PLATFORMS=cpu XLA_FLAGS="$xla_flags" \
  JAX_COORDINATOR_ADDRESS="127.0.0.1:$port" JAX_NUM_PROCESSES="$num_processes" JAX_PROCESS_ID="$i" \
    "$python" -m urbanvla_jax.train "$@" > "$log_dir/process_$i.log" 2>&1 &
  pids+=($!)
done
tail -n +1 -f "$log_dir/process_0.log" --pid "${pids[0]}" &
tailer=$!

status=0
running=("${pids[@]}")
while ((${#running[@]} > 0)); do
  set +e
  wait -n -p finished "${running[@]}"
  code=$?
  set -e
  next=()
  for pid in "${running[@]}"; do
    if [[ $pid != "$finished" ]]; then next+=("$pid"); fi
  done
  running=("${next[@]}")
  if ((code != 0 && status == 0)); then
    status=$code
    echo "$0: process with pid $finished exited with $code; stopping the others" >&2
    stop_all
  fi
done
wait "$tailer" 2>/dev/null || true
exit "$status"
