#!/usr/bin/env bash
# Install forestgen and everything its tests and measurements use:
#   apt: gcc-arm-none-eabi (Cortex-M4 cross toolchain; skipped if present)
#   pip: forestgen (editable: the checkout's templates/c and firmware_sim are used; a plain
#        `pip install .` or the wheel ships them inside the package) + test/target/peer extras
set -euo pipefail
cd "$(dirname "$0")"
if ! command -v arm-none-eabi-gcc >/dev/null 2>&1; then
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  export DEBIAN_FRONTEND=noninteractive
  $SUDO apt-get update -q
  $SUDO apt-get install -y -q --no-install-recommends gcc-arm-none-eabi
fi
python3 -m pip install -q -e ".[test]"
