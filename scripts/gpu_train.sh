#!/usr/bin/env bash
# Chained training on the device tool: train for T seconds, stop with SIGINT (train.py then ends
# after the chunk in flight, with a checkpoint), and pack the run folder into $OUT as
# run.tar.part-* (15 MiB pieces: the tool returns files of at most 16 MiB). Unpack here with
# `cat run.tar.part-* | tar -x -C runs`, carry runs/<run> (with --resume) into the next call.
# EVAL="imagenav objectnav" then evaluates the checkpoint on the GPU (3 seeds, each task at most
# EVAL_T seconds) on the datasets under EPISODES (<kind>/val.json.gz, made beforehand on a CPU by
# evaluate.default_episodes), and returns the reports as $OUT/eval.tar.
# Usage: T=500 bash scripts/gpu_train.sh new NAME train.py-args...   # runs/NAME-<stamp>
#        T=500 bash scripts/gpu_train.sh runs/NAME-<stamp> [--config.<key>=<value> ...]
# Goal-view stores live in CACHE (default /tmp/cache, which a warm machine keeps between calls):
# the carried .cache/*.npz are copied there, so a later call on the same machine need not carry them.
set -u
source "$(dirname "$0")/gpu_env.sh"
CACHE=${CACHE:-/tmp/cache}; mkdir -p "$CACHE"; cp -n .cache/*.npz "$CACHE"/ 2>/dev/null; ls "$CACHE"
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader
if [ "$1" = new ]; then
  name=$2; shift 2
  timeout -s INT -k 90 "${T:-500}" python3 train.py --workdir runs --name "$name" --no-progress --cache-dir "$CACHE" "$@"
  rc=$?; run=$(ls -d runs/"$name"-* | tail -1)
else
  run=$1; shift
  timeout -s INT -k 90 "${T:-500}" python3 train.py --resume "$run" --no-progress --cache-dir "$CACHE" "$@"
  rc=$?
fi
echo "rc=$rc run=$run"; tail -3 "$run/metrics.csv"
tar -C runs -cf - "$(basename "$run")" | split -b 15M - "$OUT/run.tar.part-"
for task in ${EVAL:-}; do
  kind=${task%_*}; [ "$kind" = instancenav ] || kind=$task
  timeout -k 10 "${EVAL_T:-150}" python3 eval.py --run "$run" --task "$task" --seeds 3 --no-progress \
    --episodes "${EPISODES:-runs/navdata/eval/datasets}/$kind/val.json.gz" 2>&1 | tail -8
done
[ -n "${EVAL:-}" ] && tar -C "$run" -cf "$OUT/eval.tar" --exclude=datasets eval
ls -la "$OUT"
