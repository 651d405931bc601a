#!/usr/bin/env bash
# On the GPU host: install astra-toolbox's wheel and the CUDA 12 runtime wheel from folder $1
# into /tmp/site, with the cuFFT forwarding shim as its libcufft.so.11 (benchmarks/NOTES-astra.md).
# Prints the cuFFT the shim forwards to; sets nothing in the caller's environment: export
#   CUFFT_SHIM_TARGET=$(cat /tmp/site/nvidia/cufft/target)
# before importing astra.
set -euo pipefail
src=${1:?usage: install-on-host.sh FOLDER-WITH-WHEELS}
here=$(cd "$(dirname "$0")" && pwd)
python3 -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade --target /tmp/site \
    "$src"/astra_toolbox-*.whl "$src"/nvidia_cuda_runtime_cu12-*.whl
mkdir -p /tmp/site/nvidia/cufft/lib
if command -v gcc >/dev/null; then bash "$here/build.sh" /tmp/site/nvidia/cufft/lib; else cp "$src/libcufft.so.11" /tmp/site/nvidia/cufft/lib/; fi
target=$(find /usr/local/cuda*/ /opt /usr/lib -name 'libcufft.so.12' 2>/dev/null | head -1)
[ -n "$target" ] || { echo "install-on-host: no libcufft.so.12 (CUDA 13 cuFFT) found on this host" >&2; exit 4; }
echo "$target" > /tmp/site/nvidia/cufft/target
echo "astra installed in /tmp/site; cuFFT shim forwards to $target"
