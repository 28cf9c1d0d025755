#!/usr/bin/env bash
# The device tool copies the whole working tree plus the carried paths, 64 MiB in all. With the
# navigator's goal-view store (17 MB) and the slim wheels (17 MB) that leaves too little room for
# the committed evidence (docs/learning/runs, pretrained/*/eval: about 27 MB), which no GPU command
# reads. `park` moves those folders to .parked/ (ignored) before a run call; `unpark` puts them
# back after it. git status shows them deleted while parked. The shipped folder's eval datasets move
# too: a local eval.py that reads pretrained/*/eval/datasets while they are parked fails, so copy
# them under runs/ first for evaluations that run beside device calls.
# Usage: bash scripts/device_park.sh park|unpark
set -eu
cd "$(dirname "$0")/.."
evidence() {  # evidence ROOT: the evidence folders under ROOT, as paths relative to it
  (cd "$1" 2>/dev/null && ls -d docs/learning/runs pretrained/*/eval 2>/dev/null) || true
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
