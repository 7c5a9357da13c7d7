#!/usr/bin/env bash
# Build the wheel, install it (with its declared dependencies) in a fresh venv outside the
# checkout and run train/export/verify from an empty folder (.ci/cli_smoke.sh).
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
tmp=$(mktemp -d "${TMPDIR:-/tmp}/fg_wheel.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
(cd "$repo" && python3 -m forestgen.core.vendor)  # forestgen/_vendor/ (gitignored) must be in the wheel
python3 -m pip wheel -q --no-deps -w "$tmp/dist" "$repo"
wheel=$(ls "$tmp"/dist/forestgen-*.whl)
python3 - "$wheel" <<'PY'
import sys, zipfile
names = set(zipfile.ZipFile(sys.argv[1]).namelist())
need = ["forestgen/templates/c/model.h.j2", "forestgen/templates/runtime/fg_runtime.h", "forestgen/firmware_sim/fg_control.c",
        "forestgen/datasets/schreiber2019/cycles_101.csv", "forestgen/_vendor/monocypher/monocypher.c"]
missing = [n for n in need if n not in names]
if missing:
    sys.exit(f"wheel lacks {missing}")
print(f"wheel {sys.argv[1].rsplit('/', 1)[-1]}: {len(names)} files")
PY
python3 -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --only-binary=:all: "$wheel"
bash "$repo/.ci/cli_smoke.sh" "$tmp/venv"
