#!/usr/bin/env bash
# The device tool copies the whole working tree plus the carried paths, 64 MiB in all. With the
# navigator's goal-view store (17 MB), the slim wheels (17 MB) and a chained run folder (19 MB)
# that leaves too little room for the committed evidence (docs/learning/runs, docs/results/cpu) and
# the shipped navigators (pretrained/<name>/ with checkpoints/, their eval reports included),
# which no training command reads (pretrained/encoder-default, which configs/default.py reads,
# stays). `park` moves those folders to .parked/ (ignored) before a run call; `unpark` puts them
# back after it. git status shows them deleted while parked: never commit then. A local eval.py of
# a shipped folder fails while it is parked, so copy it under runs/ first for evaluations that run
# beside device calls.
# Usage: bash scripts/device_park.sh park|unpark
set -eu
cd "$(dirname "$0")/.."
evidence() {  # evidence ROOT: the evidence folders under ROOT, as paths relative to it
  (cd "$1" 2>/dev/null || exit 0; ls -d docs/learning/runs docs/results/cpu 2>/dev/null
   for d in pretrained/*/checkpoints; do [ ! -d "$d" ] || dirname "$d"; done) || true
}
case ${1:-} in
  park) for p in $(evidence .); do mkdir -p ".parked/$(dirname "$p")"; mv "$p" ".parked/$p"; done ;;
  unpark) for p in $(evidence .parked); do
            if [ -e "$p" ]; then echo "$p exists: left .parked/$p where it is" >&2; else mv ".parked/$p" "$p"; fi
          done
          [ ! -d .parked ] || find .parked -depth -type d -empty -delete ;;
  *) echo "usage: $0 park|unpark" >&2; exit 2 ;;
esac
git ls-files -z | xargs -0 du -cb 2>/dev/null | tail -1 | sed 's/total/bytes of tracked files present/'
