#!/usr/bin/env bash
# The declared minimum versions (pyproject.toml's `>=` bounds pinned with `==`), on the oldest
# supported Python when it is installed ($FG_MIN_PYTHON overrides): install them in a fresh venv, install forestgen (no deps),
# run the CLI smoke outside the checkout and the tests that exercise every dependency.
set -euo pipefail
repo=$(cd "$(dirname "$0")/.." && pwd)
tmp=$(mktemp -d "${TMPDIR:-/tmp}/fg_min.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
pins=$(python3 - "$repo/pyproject.toml" <<'PY'
import re, sys, tomllib
deps = tomllib.load(open(sys.argv[1], "rb"))["project"]["dependencies"]
for d in deps:
    m = re.fullmatch(r"([A-Za-z0-9_.-]+)>=([0-9.]+)", d.replace(" ", ""))
    if not m:
        sys.exit(f"dependency {d!r} has no plain '>=' lower bound")
    print(f"{m[1]}=={m[2]}")
PY
)
py=${FG_MIN_PYTHON:-python3}
[ -z "${FG_MIN_PYTHON:-}" ] && python3.10 --version >/dev/null 2>&1 && py=python3.10
echo "minimum versions on $($py --version): $(echo $pins)"
$py -m venv "$tmp/venv"
"$tmp/venv/bin/python" -m pip install -q --only-binary=:all: $pins "pytest>=7"
"$tmp/venv/bin/python" -m pip install -q --no-deps "$repo"
bash "$repo/.ci/cli_smoke.sh" "$tmp/venv"
cd "$repo"
"$tmp/venv/bin/python" -m pytest -q -p no:cacheprovider --disable-warnings -m "not target" tests/forest/test_hybrid.py tests/forest/test_modelio.py \
  tests/data/test_features.py tests/study/test_protocol.py tests/codegen/test_codegen.py tests/codegen/test_harness.py tests/device/test_device_features.py \
  tests/update/test_signing.py
