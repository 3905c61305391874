#!/usr/bin/env bash
# The mountain-car learner on aarch64, emulated: does it compute the same bits as here?
#
#   bench/aarch64.sh [DIR]      # DIR (default /tmp/sonqld-aarch64) holds the tree and the wheels
#
# Builds, once, a Debian arm64 tree with its Python 3.11 (mmdebstrap), the aarch64 wheels of the
# versions this checkout's .venv has (numba, llvmlite, numpy, pydantic, gymnasium, msgpack) and
# torch 2.9.1, PyPI's aarch64 CPU build (torch only holds the tensors here: the arithmetic is
# numba's); then runs bench/mountain_car_digest.py natively and under qemu-aarch64 and compares.
# Needs root for apt (qemu-user, mmdebstrap) and the package registries; about 20 minutes,
# most of it the emulated learning and evaluation (numba compiling: ≈ 4 minutes, the first time).
set -euo pipefail
cd "$(dirname "$0")/.."
dir=${1:-/tmp/sonqld-aarch64}
root=$dir/root site=$dir/site
mkdir -p "$dir"
platform=(--platform manylinux2014_aarch64 --platform manylinux_2_17_aarch64
          --platform manylinux_2_28_aarch64 --python-version 3.11 --only-binary=:all: --no-deps)
command -v qemu-aarch64 >/dev/null && command -v mmdebstrap >/dev/null ||
  apt-get install -y qemu-user mmdebstrap
[ -x "$root/usr/bin/python3.11" ] ||
  mmdebstrap --arch=arm64 --variant=extract --include=python3.11,libstdc++6,zlib1g \
    bookworm "$root" http://deb.debian.org/debian
if [ ! -d "$site/numba" ]; then
  pins=$(.venv/bin/pip list --format=freeze | grep -iE '^(numba|llvmlite|numpy|pydantic|pydantic.core|annotated.types|typing.extensions|typing.inspection|gymnasium|cloudpickle|farama.notifications|msgpack)==')
  # --no-deps: pip would read torch's CUDA markers as this x86-64 machine's
  # shellcheck disable=SC2086
  .venv/bin/pip install -q --target "$site" "${platform[@]}" $pins \
    torch==2.9.1 filelock sympy mpmath networkx jinja2 markupsafe fsspec
fi
.venv/bin/python bench/mountain_car_digest.py --out "$dir/native.json"
qemu-aarch64 -L "$root" -E PYTHONPATH="$site:$PWD" -E NUMBA_CACHE_DIR="$dir/numba-cache" \
  "$root/usr/bin/python3.11" bench/mountain_car_digest.py --out "$dir/aarch64.json" \
  --against "$dir/native.json"
