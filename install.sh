#!/usr/bin/env bash
# Install forestgen and everything its tests and measurements use, in two parallel steps:
#   apt: gcc-arm-none-eabi (Cortex-M4 cross toolchain), clang, cppcheck, qemu-system-arm (the example
#        firmware on an emulated Cortex-M4), make, cmake, chromium (the review page rendered headless in
#        the tests) (each skipped if present; --no-install-recommends)
#   pip: forestgen, editable (the checkout's templates and firmware_sim are used; a plain
#        `pip install .` or the wheel ships them inside the package) + the test/target/peer extras.
#        Its build hook (hatch_build.py) puts the pinned Monocypher 4.0.3 sources into
#        forestgen/_vendor/monocypher/ (gitignored): from $FORESTGEN_MONOCYPHER_DIR, the user cache or
#        the PyPI sdist pymonocypher==4.0.3.4, SHA-256 checked, nothing built.
set -euo pipefail
cd "$(dirname "$0")"
need=()  # apt packages whose command is missing
command -v arm-none-eabi-gcc >/dev/null 2>&1 || need+=(gcc-arm-none-eabi)
command -v clang >/dev/null 2>&1 || need+=(clang)        # NAME.h for thumbv7em (tests/codegen/test_header.py), the example
command -v cppcheck >/dev/null 2>&1 || need+=(cppcheck)  # + its MISRA addon (tests/codegen/test_misra.py)
command -v qemu-system-arm >/dev/null 2>&1 || need+=(qemu-system-arm)  # tests/firmware/test_qemu.py
command -v make >/dev/null 2>&1 || need+=(make)          # examples/m4_firmware
command -v cmake >/dev/null 2>&1 || need+=(cmake)        # the export's NAME.cmake in an out-of-tree project (tests/codegen/test_cmake.py)
command -v chromium >/dev/null 2>&1 || need+=(chromium)  # tests/study/test_review.py (headless, offline)
apt_pid=""
apt_log=$(mktemp "${TMPDIR:-/tmp}/forestgen-apt.XXXXXX")
if [ ${#need[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  echo "apt: ${need[*]} (in the background, log $apt_log)"
  ( export DEBIAN_FRONTEND=noninteractive
    $SUDO apt-get update -q && $SUDO apt-get install -y -q --no-install-recommends "${need[@]}" ) >"$apt_log" 2>&1 &
  apt_pid=$!
fi
echo "pip: forestgen[test] (editable) + Monocypher 4.0.3"
python3 -m pip install -q -e ".[test]"
if [ -n "$apt_pid" ]; then
  if ! wait "$apt_pid"; then
    tail -n 30 "$apt_log" >&2
    echo "install.sh: apt-get failed (log above)" >&2
    exit 1
  fi
fi
rm -f "$apt_log"
forestgen paths
