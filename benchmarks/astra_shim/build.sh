#!/usr/bin/env bash
# Builds libcufft.so.11 (the forwarding shim) into the folder given (default: here).
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
out=${1:-$here}
mkdir -p "$out"
gcc -shared -fPIC -O2 -Wall -Wl,-soname,libcufft.so.11 -Wl,--version-script="$here/libcufft.map" \
    -o "$out/libcufft.so.11" "$here/cufft_forward.c" -ldl
