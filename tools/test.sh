#!/usr/bin/env bash
# Runs every test: the GoogleTest suite (Vulkan on whatever device is present,
# lavapipe on a machine without a GPU, validation layer on) and the Python
# reference's tests, all through ctest. Builds first if needed.
set -euo pipefail
cd "$(dirname "$0")/.."
export XDG_RUNTIME_DIR="${XDG_RUNTIME_DIR:-/tmp}"
[ -f build/CMakeCache.txt ] || cmake -S . -B build -DCMAKE_BUILD_TYPE=Release
cmake --build build -j "$(nproc 2>/dev/null || echo 2)"
ctest --test-dir build --output-on-failure -j 2 "$@"
