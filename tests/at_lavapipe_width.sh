#!/usr/bin/env bash
# Runs the Vulkan tests again with lavapipe compiling for another vector width,
# which gives its device another subgroup size: 128 bits give 4 lanes, 512 give
# 16 (the default 256 gives 8). Shaders size workgroups and reductions by the
# device's subgroup size, which differs across vendors (8 to 64), so each size
# lavapipe can run is tested. llvmpipe supports 128 to 512 bits: at 64 it
# crashes compiling shaders, and at 1024 it runs only 16 lanes of a 32-lane
# subgroup. Skipped (exit 77) where the default device is not lavapipe.
#   usage: at_lavapipe_width.sh BITS SCALEHP_CLI SCALEHP_TESTS CACHE_DIR GTEST_FILTER
set -euo pipefail
bits=$1 cli=$2 tests=$3 cache=$4 filter=$5
export LP_NATIVE_VECTOR_WIDTH=$bits XDG_CACHE_HOME=$cache  # its own shader caches
devices=$("$cli" devices)
default=$(printf '%s\n' "$devices" | awk '/^\*/{on=1; print; next} /^ ?[0-9*]+:/{on=0} on')
if ! grep -q 'llvmpipe' <<<"$default"; then
  echo "skipped: the default Vulkan device is not lavapipe"
  exit 77
fi
want=$((bits / 32))
got=$(grep -oP 'subgroup size\s+\K[0-9]+' <<<"$default")
if [ "$got" != "$want" ]; then
  echo "error: LP_NATIVE_VECTOR_WIDTH=$bits gave subgroup size $got, not $want" >&2
  exit 1
fi
echo "lavapipe at $bits bits: subgroup size $got"
exec "$tests" --gtest_brief=1 --gtest_filter="$filter"
