#!/usr/bin/env bash
# Installs what an offline GPU host lacks from folders copied beside the checkout (tools/README.md),
# then prints the environment that bench/gpu.sh needs there:
#   .whl/  wheels (mujoco 3.3.0, mujoco-mjx, metaworld, gymnasium, ...) -> $SITE, installed with --no-deps
#   .gl/   Debian packages of the EGL loader (libegl1, libglvnd0, ...) -> unpacked into /, for MUJOCO_GL=egl
#   .warp/ tools/make_warp_bundle.sh's parts; they may arrive over several transfers: each run stages the
#          ones present in $STAGE and installs the bundle into $SITE317 once their sha256 matches
#   .wkc/  MuJoCo Warp's compiled CUDA kernels (tools/warp_aot_cache.py) -> $WARP_CACHE_PATH
# Each step runs once per host (it is skipped when its target exists); run it from the checkout's root.
#
#   bash tools/offline_install.sh && eval "$(bash tools/offline_install.sh --env)"
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-python3}
SITE=${SITE:-/tmp/site}
SITE317=${SITE317:-/tmp/site317}
STAGE=${STAGE:-/tmp/warp_parts}
WARP_CACHE_PATH=${WARP_CACHE_PATH:-/tmp/warp_cache}

if [ "${1:-}" = --env ]; then
  echo "export PYTHONPATH=$SITE\${PYTHONPATH:+:\$PYTHONPATH}"
  [ -d "$SITE317/warp" ] && echo "export WARP_PY=\"env PYTHONPATH=$SITE317:$SITE WARP_CACHE_PATH=$WARP_CACHE_PATH $PY\""
  exit 0
fi

pip_target() {  # pip_target DIR WHEEL...: wheels installed into DIR without their dependencies
  local dir=$1; shift
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target "$dir" "$@"
}

if [ -d .whl ] && [ ! -d "$SITE/mujoco" ]; then
  pip_target "$SITE" .whl/*.whl && echo "wheels installed in $SITE"
fi

if [ -d .gl ] && ! ldconfig -p | grep -q libEGL.so.1; then
  for f in .gl/*.deb; do dpkg -x "$f" /; done
  ldconfig && echo "EGL loader installed"
fi

if [ -d .warp ] && [ ! -d "$SITE317/warp" ]; then
  mkdir -p "$STAGE" && cp -n .warp/part* "$STAGE"/ 2>/dev/null || true
  [ -f .warp/sha256 ] && cp .warp/sha256 "$STAGE/sha256"
  want=$(cut -d' ' -f1 "$STAGE/sha256" 2>/dev/null || true)
  if [ -n "$want" ] && [ "$(cat "$STAGE"/part* | sha256sum | cut -d' ' -f1)" = "$want" ]; then
    unpacked=$(mktemp -d)
    cat "$STAGE"/part* | xz -d | tar -x -C "$unpacked"
    pip_target "$SITE317" "$unpacked"/*.whl
    cp -r "$unpacked"/warp "$unpacked"/warp_lang-*.dist-info "$SITE317"/
    rm -rf "$unpacked"
    echo "Warp route installed in $SITE317"
  else
    echo "Warp bundle: $(ls "$STAGE"/part* 2>/dev/null | wc -l) part(s) staged in $STAGE, sha256 not matched yet"
  fi
fi

if [ -d .wkc ] && [ ! -d "$WARP_CACHE_PATH" ]; then
  have=$(cat .wkc/warp_kcache.tar.xz.* | sha256sum | cut -d' ' -f1)
  if [ "$have" = "$(cut -d' ' -f1 .wkc/warp_kcache.sha256)" ]; then
    unpacked=$(mktemp -d)
    cat .wkc/warp_kcache.tar.xz.* | xz -d | tar -x -C "$unpacked"
    mkdir -p "$(dirname "$WARP_CACHE_PATH")" && mv "$unpacked/warp_cache" "$WARP_CACHE_PATH" && rm -rf "$unpacked"
    echo "Warp kernel cache: $(ls "$WARP_CACHE_PATH" | wc -l) entries in $WARP_CACHE_PATH"
  else
    echo "Warp kernel cache: .wkc/ parts do not match .wkc/warp_kcache.sha256; the kernels will be compiled"
  fi
fi
