#!/usr/bin/env bash
# Several CPU-default-sized training arms side by side on one GPU (device tool), each trained for at
# most T seconds (SIGINT: train.py ends after the chunk in flight, with a checkpoint), then
# evaluated on eval.py's default 500 ImageNav val episodes (3 seeds, --tag e500). The arms' run
# folders come back as $OUT/arms.tar.part-* (unpack here: cat arms.tar.part-* | tar -x -C runs).
# Carry the arms' goal-view store (.cache) so that no arm builds it on the GPU machine.
# Usage: T=300 bash scripts/gpu_arms.sh "NAME train.py-args..." "NAME train.py-args..." ...
set -u
source "$(dirname "$0")/gpu_env.sh"
export XLA_PYTHON_CLIENT_MEM_FRACTION=${MEM:-0.15}
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
arm() {  # arm NAME ARGS...: train, then evaluate
  local name=$1; shift
  timeout -s INT -k 60 "${T:-300}" python3 train.py --workdir runs --name "$name" --no-progress "$@" >"runs/$name.log" 2>&1
  local rc=$? run; run=$(ls -d runs/"$name"-2* | grep -v '\.log$' | tail -1)
  echo "$name: train rc=$rc $(tail -1 "$run/metrics.csv" | cut -c1-80)"
  python3 eval.py --run "$run" --task imagenav --seeds 3 --no-baselines --no-progress --tag e500 >"$run.eval.log" 2>&1
  echo "$name: $(grep -i "success" "$run.eval.log" | head -2 | tr '\n' ' ')"
}
mkdir -p runs
for spec in "$@"; do
  # shellcheck disable=SC2086
  arm $spec &
  sleep 2
done
wait
tar -C runs -cf - --exclude='checkpoints' . | split -b 15M - "$OUT/arms.tar.part-"
ls -la "$OUT"
