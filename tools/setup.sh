#!/usr/bin/env bash
# Installs the Debian 12 packages the project needs and builds it into build/.
#   tools/setup.sh            install (apt-get, as root or through sudo) and build
#   SCALEHP_SKIP_APT=1 tools/setup.sh   build only
set -euo pipefail
cd "$(dirname "$0")/.."

PACKAGES=(
  build-essential cmake pkg-config git
  libvulkan-dev mesa-vulkan-drivers vulkan-validationlayers vulkan-tools glslang-tools
  libeigen3-dev libopencv-dev libjpeg-dev libpng-dev libstb-dev nlohmann-json3-dev libgtest-dev
  python3 python3-torch python3-numpy python3-opencv python3-scipy python3-pytest
  locales  # the definitions a test compiles a decimal-comma locale from (tests/locale_test.cpp)
  libopenblas0-pthread  # Debian's torch uses libblas.so.3: OpenBLAS trains ~4x faster than the reference BLAS
)

if [ "${SCALEHP_SKIP_APT:-0}" != 1 ]; then
  SUDO=""
  [ "$(id -u)" = 0 ] || SUDO=sudo
  missing=()
  for p in "${PACKAGES[@]}"; do
    dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
  done
  if [ ${#missing[@]} -gt 0 ]; then
    echo "setup: installing ${missing[*]}"
    $SUDO apt-get update -q
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -q --no-install-recommends "${missing[@]}"
  else
    echo "setup: every Debian package is installed"
  fi
fi

jobs=$(nproc 2>/dev/null || echo 2)
cmake -S . -B build -DCMAKE_BUILD_TYPE=Release
cmake --build build -j "$jobs"
echo "setup: built build/scalehp"
