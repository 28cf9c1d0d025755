#!/usr/bin/env bash
# Controlled training runs side by side on one machine (docs/LEARNING.md): every variant of SPEC
# for every seed, P runs at a time, then each run's ImageNav evaluation on held-out val houses.
#   bash scripts/learning_grid.sh SPEC "0 1 2" [P]
# SPEC: one variant a line, "label --config.key=value ...", '#' lines skipped; the base recipe is
# CONFIG (default configs/default.py). Writes runs under $WORK (default runs/grid) and packs
# their metrics.csv, config.json, eval reports and logs into $OUT/grid.tgz as it goes.
set -u
here=$(dirname "$0")
[ -n "${GPU:-}" ] && source "$here/gpu_env.sh"
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
spec=$1; seeds=$2; par=${3:-4}
WORK=${WORK:-runs/grid}; CONFIG=${CONFIG:-configs/default.py}; PY=${PY:-python3}
T_RUN=${T_RUN:-480}; EVAL=${EVAL:-imagenav}
mkdir -p "$WORK/logs"
# One process builds the shared goal-view store first, so the parallel runs only read it.
$PY -c "from psljax import experiment, recipes; experiment.build(recipes.load_config_file('$CONFIG'))" >"$WORK/logs/store.log" 2>&1 || { tail "$WORK/logs/store.log"; exit 1; }
one() {  # one LABEL SEED OVERRIDES...
  local label=$1 seed=$2; shift 2
  local log="$WORK/logs/$label-s$seed.log"
  timeout "$T_RUN" $PY train.py --config="$CONFIG" --workdir "$WORK" --name "$label-s$seed" --no-progress \
    --config.seed="$seed" --config.log.tensorboard=false "$@" >"$log" 2>&1
  echo "rc=$?" >>"$log"
  local run; run=$(ls -d "$WORK/$label-s$seed"-* 2>/dev/null | tail -1)
  [ -n "$run" ] && for task in $EVAL; do
    $PY eval.py --run "$run" --task "$task" --no-progress --seeds 1 >>"$log" 2>&1; done
  grep -E "^\| |trained|rc=" "$log" | tail -6
}
pack() {  # the results so far, replaced atomically (a cut-off call still returns a whole archive)
  tar czf "$OUT/grid.tgz.$$" "$WORK"/*/metrics.csv "$WORK"/*/config.json "$WORK"/*/eval/*.json "$WORK"/logs \
    2>/dev/null; mv -f "$OUT/grid.tgz.$$" "$OUT/grid.tgz"
}
export -f one pack; export WORK CONFIG PY T_RUN EVAL OUT
grep -v '^\s*#' "$spec" | grep -v '^\s*$' | while read -r label overrides; do
  for s in $seeds; do echo "$label $s $overrides"; done
done | xargs -d '\n' -n1 -P "$par" bash -c 'one $1; pack' _
pack
echo "packed $(tar tzf "$OUT/grid.tgz" | wc -l) files into $OUT/grid.tgz"
