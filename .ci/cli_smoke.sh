#!/usr/bin/env bash
# The installed forestgen, run from an empty folder outside the checkout: train (small), export, verify,
# firmware (host control loop), a unit provisioned and a signed update blob for it checked by inspect, and the example firmware built
# from the installed package for an STM32F407 (when the cross toolchain is there). Fails if forestgen,
# its C or its firmware sources resolve into the checkout.
#   usage: .ci/cli_smoke.sh VENV
set -euo pipefail
venv=$1
repo=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d "${TMPDIR:-/tmp}/fg_cli_smoke.XXXXXX")
trap 'rm -rf "$work"' EXIT
cd "$work"
export XDG_CACHE_HOME="$work/cache"  # no per-user Monocypher copy: the package must ship its own
fg="$venv/bin/forestgen"
"$fg" paths --json > paths.json
"$venv/bin/python" - "$repo" <<'PY'
import json, sys
from pathlib import Path
repo = Path(sys.argv[1]).resolve()
for what, p in json.load(open("paths.json")).items():
    print(f"{what}: {p}")
    if what != "cache" and repo in Path(p).resolve().parents:
        sys.exit(f"{what} resolves into the checkout {repo}: the installed package is not self-contained")
PY
"$fg" train --out base.npz --subjects 2014001 2014004 2014007 --n-estimators 10 --max-depth 5 --quiet
"$fg" export base.npz --out export --name smoke
"$fg" verify export
"$fg" firmware export --subject 2014007
"$fg" adapt base.npz --subject 2014014 --policy threshold:1.0 --out adapted.npz > /dev/null
"$fg" keygen --out clinic
"$fg" provision --out unit --device-id 0123456789abcdef0123456789abcdef
"$fg" export adapted.npz --out release --name smoke --blob --sign clinic.pem \
  --device-id 0123456789abcdef0123456789abcdef
cat release/smoke_blobs/segment_*.fgsb > update.img  # a release is installed whole: one image, its blobs back to back
"$fg" inspect update.img --pubkey clinic.pub --base release --provision unit.fgpr
if command -v arm-none-eabi-gcc >/dev/null 2>&1 && command -v make >/dev/null 2>&1; then
  "$fg" firmware export --subject 2014007 --write-features export
  make -s -C "$("$venv/bin/python" -c 'import json; print(json.load(open("paths.json"))["example"])')" \
    MODEL_DIR="$work/export" NAME=smoke BOARD=stm32f407 BUILD_DIR="$work/m4"
  test -s "$work/m4/firmware.elf"
fi
echo "cli smoke OK ($("$venv/bin/python" -c 'import forestgen; print(forestgen.__version__)'))"
