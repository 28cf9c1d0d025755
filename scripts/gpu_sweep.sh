#!/usr/bin/env bash
# One GPU benchmark sweep for the device tool: installs the carried wheels (.whl, see
# docs/PERFORMANCE.md), then runs the named benchmarks in turn, writing each one's output under
# $OUT as it goes so that a cut-off run still returns what it measured.
# Usage: bash scripts/gpu_sweep.sh [render|physics|env|clip|bank|train|train_psl|train_nav ...]
# train_psl runs the paper-scale recipe at PSL_ENVS=256 (PSL's 256 envs in all): at 1,024 its update
# needs 177 GiB, more than an H200 holds (docs/PERFORMANCE.md, 2026-12-24); its store build and
# compile took more than 260 s there, hence T_PSL=420.
set -u
source "$(dirname "$0")/gpu_env.sh"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/summary.txt"
run() {  # run NAME TIMEOUT_S CMD...
  local name=$1 t=$2; shift 2
  echo "=== $name: $*" | tee -a "$OUT/summary.txt"
  timeout "$t" "$@" >"$OUT/$name.log" 2>&1; echo "rc=$?" >>"$OUT/$name.log"
  grep -v -i "warp" "$OUT/$name.log" | tail -30 | tee -a "$OUT/summary.txt"
}
N=${NUM_ENVS:-4096}
[ $# -gt 0 ] || set -- render env
for s in "$@"; do
  case $s in
    render) run render "${T_RENDER:-120}" python3 -m envs.render --bench --num-envs "$N" --size 64 128 --methods cull --repeats 3 --peer-mjx "${PEER_B:-256}" --json "$OUT/render.json" ;;
    physics) run physics 60 python3 -m envs.physics --num-envs "$N" --steps 50 ;;
    env) run env "${T_ENV:-90}" python3 -m envs.bench --num-envs "$N" --size 64 --out "$OUT/env.json" ;;
    clip) run clip 120 python3 -m psljax.clip.bench --json "$OUT/clip.json" ;;
    bank) run bank 60 python3 -m psljax.support_bank --bench --num-bank 100000 --dim 1024 --json "$OUT/bank.json" ;;
    train) run train "${T_TRAIN:-240}" python3 -m psljax.bench_train --num-envs "$N" --config.env.image_size=64 --json "$OUT/train.json" ;;
    train_psl) run train_psl "${T_PSL:-420}" python3 -m psljax.bench_train --config configs/psl.py --random-clip --num-envs "${PSL_ENVS:-256}" --repeats 2 --config.env.houses=train:4 --config.env.num_goals=4 --config.store.num_yaws=4 --config.store.num_keep=2 --config.ppo.updates_per_chunk=2 --json "$OUT/train_psl.json" ;;
    train_nav) for n in ${NAV_ENVS:-1024 4096}; do  # carry the store of NAV_HOUSES (train:160: .cache/store-0f2a11bdbdc165a4.npz; train:512, the recipe's own: .cache/store-42f4caf6b66042cf.npz)
        run "train_nav_$n" "${T_NAV:-180}" python3 -m psljax.bench_train --config configs/navigator.py --config.env.houses="${NAV_HOUSES:-train:160}" --num-envs "$n" --repeats 2 --json "$OUT/train_nav_$n.json"; done ;;
  esac
done
