#!/usr/bin/env bash
# A wheel built from a fresh clone (no forestgen/_vendor, an empty user cache: its build hook must fetch
# and hash-check Monocypher itself), installed with its declared dependencies in a fresh venv outside
# the checkout, then the CLI smoke from an empty folder (.ci/cli_smoke.sh).
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
tmp=$(mktemp -d "${TMPDIR:-/tmp}/fg_wheel.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
git clone -q "$repo" "$tmp/clone"
XDG_CACHE_HOME="$tmp/empty_cache" python3 -m pip wheel -q --no-deps -w "$tmp/dist" "$tmp/clone"
wheel=$(ls "$tmp"/dist/forestgen-*.whl)
python3 - "$wheel" <<'PY'
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
need = ["forestgen/templates/c/model.h.j2", "forestgen/templates/runtime/fg_runtime.h", "forestgen/firmware_sim/fg_control.c",
        "forestgen/examples/m4_firmware/Makefile", "forestgen/datasets/schreiber2019/cycles_101.csv",
        "forestgen/_vendor/monocypher/monocypher.c", "forestgen/_vendor/monocypher/LICENSE.txt"]
missing = [n for n in need if n not in names]
if missing:
    sys.exit(f"wheel lacks {missing}")
print(f"wheel {sys.argv[1].rsplit('/', 1)[-1]}: {len(names)} files")
PY
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --only-binary=:all: "$wheel"
bash "$repo/.ci/cli_smoke.sh" "$tmp/venv"
