# Sourced by the GPU scripts: installs the carried wheels ($WHEELS; default .whl if it was carried,
# else .whl-slim from scripts/slim_wheels.sh; docs/PERFORMANCE.md) into /tmp/site and sets the
# environment; OUT is where the device tool collects files.
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
if [ -z "${WHEELS:-}" ]; then if [ -d .whl ]; then WHEELS=.whl; else WHEELS=.whl-slim; fi; fi
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$WHEELS"/*.whl >"$OUT/pip.log" 2>&1 || { cat "$OUT/pip.log"; exit 1; }
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache}
