# Sourced by the GPU scripts: installs the carried wheels ($WHEELS; default .whl if it was carried,
# else .whl-slim from scripts/slim_wheels.sh; docs/PERFORMANCE.md) into /tmp/site and sets the
# environment; OUT is where the device tool collects files. A warm machine keeps /tmp between
# calls, so the install is skipped when /tmp/site already holds the same wheels (by name), or when
# no wheels were carried and an earlier call installed some (then the carry has room for two runs).
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
if [ -z "${WHEELS:-}" ]; then if [ -d .whl ]; then WHEELS=.whl; else WHEELS=.whl-slim; fi; fi
stamp=$(ls "$WHEELS" 2>/dev/null | md5sum | cut -c1-16)
if [ ! -d "$WHEELS" ] && [ -s /tmp/site/.wheels ]; then  # not carried: a warm machine's earlier install
  echo "no $WHEELS carried: using the wheels an earlier call installed in /tmp/site" >>"$OUT/pip.log"
elif [ ! -d "$WHEELS" ]; then
  echo "no $WHEELS carried and none installed in /tmp/site (a fresh machine): carry the wheels" | tee -a "$OUT/pip.log"; exit 3
elif [ "$(cat /tmp/site/.wheels 2>/dev/null)" = "$stamp" ]; then
  echo "wheels already installed in /tmp/site ($stamp)" >>"$OUT/pip.log"  # appended: a first install's log stays
else
  python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site "$WHEELS"/*.whl >"$OUT/pip.log" 2>&1 || { cat "$OUT/pip.log"; exit 1; }
  echo "$stamp" >/tmp/site/.wheels
fi
export PYTHONPATH=/tmp/site:$PWD XLA_PYTHON_CLIENT_PREALLOCATE=false PYTHONUNBUFFERED=1 HF_HUB_OFFLINE=1
export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-/tmp/jaxcache}
