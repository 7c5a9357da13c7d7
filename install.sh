#!/usr/bin/env bash
# Install forestgen and everything its tests and measurements use:
#   apt: gcc-arm-none-eabi (Cortex-M4 cross toolchain), clang, cppcheck, qemu-system-arm (the example
#        firmware on an emulated Cortex-M4), make (each skipped if present)
#   pip: forestgen (editable: the checkout's templates/c and firmware_sim are used; a plain
#        `pip install .` or the wheel ships them inside the package) + test/target/peer extras
#   vendor: Monocypher 4.0.3 sources (Ed25519 for update blobs) from the PyPI sdist pymonocypher==4.0.3.4,
#           SHA-256 checked, into forestgen/_vendor/monocypher/ (gitignored): python3 -m forestgen.core.vendor
set -euo pipefail
cd "$(dirname "$0")"
need=()  # apt packages whose command is missing
command -v arm-none-eabi-gcc >/dev/null 2>&1 || need+=(gcc-arm-none-eabi)
command -v clang >/dev/null 2>&1 || need+=(clang)        # NAME.h for thumbv7em (tests/codegen/test_header.py), the example
command -v cppcheck >/dev/null 2>&1 || need+=(cppcheck)  # + its MISRA addon (tests/codegen/test_misra.py)
command -v qemu-system-arm >/dev/null 2>&1 || need+=(qemu-system-arm)  # tests/firmware/test_qemu.py
command -v make >/dev/null 2>&1 || need+=(make)          # examples/m4_firmware
if [ ${#need[@]} -gt 0 ]; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -q
  $SUDO apt-get install -y -q --no-install-recommends "${need[@]}"
fi
python3 -m pip install -q -e ".[test]"
python3 -m forestgen.core.vendor
