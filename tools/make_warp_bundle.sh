#!/usr/bin/env bash
# Builds .warp/ (ignored by git): MJX's Warp route packed for a GPU host with no network that
# takes files in transfers of limited size (tools/README.md). mujoco 3.17.0 + mujoco-mjx 3.17.0
# wheels and warp-lang 1.18.0 unpacked without warp-clang.so (its CPU compiler: 67 MB, unused on
# a GPU; Warp loads it only if present) and without its examples and tests, in one xz'd tar split
# in PARTS parts (default 2, ~58 MB each), plus the tar's sha256. tools/offline_install.sh on the
# host collects the parts and installs them once all are there. Python 3.12 wheels (PYVER).
#
#   bash tools/make_warp_bundle.sh          # ~3 min on 2 cores; downloads ~180 MB from PyPI (OUTDIR=.warp)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-$PWD/.venv/bin/python}
PYVER=${PYVER:-3.12}
PARTS=${PARTS:-2}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
$PY -m pip download -q --no-deps --python-version "$PYVER" --only-binary=:all: --platform manylinux_2_28_x86_64 \
  --platform manylinux_2_27_x86_64 --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 \
  -d "$work/whl" mujoco==3.17.0 mujoco-mjx==3.17.0 warp-lang==1.18.0
mkdir -p "$work/bundle" "$work/warp"
(cd "$work/warp" && $PY -m zipfile -e "$work"/whl/warp_lang-1.18.0-*.whl .)
rm -rf "$work/warp/warp/bin/warp-clang.so" "$work/warp/warp/examples" "$work/warp/warp/tests"
mv "$work"/warp/warp "$work"/warp/warp_lang-1.18.0.dist-info "$work/bundle/"
cp "$work"/whl/mujoco-3.17.0-*.whl "$work"/whl/mujoco_mjx-3.17.0-*.whl "$work/bundle/"
tar -C "$work/bundle" -cf - . | xz -T0 -6 > "$work/warp317.tar.xz"
OUTDIR=${OUTDIR:-.warp}
rm -rf "$OUTDIR" && mkdir -p "$OUTDIR"
split -n "$PARTS" -d "$work/warp317.tar.xz" "$OUTDIR/part"
sha256sum "$work/warp317.tar.xz" | cut -d' ' -f1 > "$OUTDIR/sha256"
ls -la "$OUTDIR" && echo "sha256 $(cat "$OUTDIR/sha256")"
