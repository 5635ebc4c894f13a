#!/usr/bin/env bash
# UrbanVLA training on a Cloud TPU VM slice: create (or reuse) the slice, install this checkout on
# every worker, mount the bucket, and start the same command on all workers.
#
#   TPU_NAME=urbanvla ZONE=us-east5-a BUCKET=my-bucket launch/tpu_pod.sh [train args...]
#
# Fill in: TPU_NAME (the slice), ZONE, BUCKET (a GCS bucket; runs go to gs://BUCKET/runs/RUN_NAME,
# mounted with gcsfuse at /gcs/BUCKET on every worker). Optional: ACCELERATOR_TYPE (default v5p-64),
# RUNTIME_VERSION (default v2-alpha-tpuv5), CONFIG (default configs/sft.py:navfom7b), RUN_NAME
# (default the config's name), PROJECT (default gcloud's).
set -euo pipefail

: "${TPU_NAME:?set TPU_NAME}" "${ZONE:?set ZONE}" "${BUCKET:?set BUCKET}"
accelerator=${ACCELERATOR_TYPE:-v5p-64}
runtime=${RUNTIME_VERSION:-v2-alpha-tpuv5}
config=${CONFIG:-configs/sft.py:navfom7b}
size=$(sed -n 's/^[^:]*://p' <<< "$config")
run_name=${RUN_NAME:-$(basename "${config%%:*}" .py)${size:+_$size}}
workdir=/gcs/$BUCKET/runs/$run_name
gcloud_tpu=(gcloud compute tpus tpu-vm)
where=(--zone "$ZONE")
if [[ -n "${PROJECT:-}" ]]; then where+=(--project "$PROJECT"); fi

if ! "${gcloud_tpu[@]}" describe "$TPU_NAME" "${where[@]}" > /dev/null 2>&1; then
  "${gcloud_tpu[@]}" create "$TPU_NAME" "${where[@]}" --accelerator-type "$accelerator" --version "$runtime"
fi

# This checkout's tracked files (with their local changes), installed on every worker.
archive=$(mktemp --suffix=.tar.gz)
trap 'rm -f "$archive"' EXIT
git -C "$(dirname "$0")/.." ls-files -z | tar -C "$(dirname "$0")/.." --null -T - -czf "$archive"
"${gcloud_tpu[@]}" scp "$archive" "$TPU_NAME:urbanvla_jax.tar.gz" "${where[@]}" --worker=all
"${gcloud_tpu[@]}" ssh "$TPU_NAME" "${where[@]}" --worker=all --command \
  "mkdir -p ~/urbanvla_jax && tar -xzf ~/urbanvla_jax.tar.gz -C ~/urbanvla_jax && pip install -q -e \"\$HOME/urbanvla_jax[tpu]\" \
   && sudo mkdir -p /gcs/$BUCKET && (mountpoint -q /gcs/$BUCKET || sudo gcsfuse --implicit-dirs -o allow_other $BUCKET /gcs/$BUCKET)"

# The same command on every worker; JAX finds the slice's workers itself (URBANVLA_DISTRIBUTED=1).
args=$(printf ' %q' "$@")
"${gcloud_tpu[@]}" ssh "$TPU_NAME" "${where[@]}" --worker=all --command \
  "cd ~/urbanvla_jax && URBANVLA_DISTRIBUTED=1 python -m urbanvla_jax.train --config $config --workdir $workdir --no-progress$args"
