#!/usr/bin/env bash
# The installed forestgen, run from an empty folder outside the checkout: train (small), export,
# verify, firmware (host control loop). Fails if forestgen, its C templates or its firmware sources resolve into the checkout.
#   usage: .ci/cli_smoke.sh VENV
set -euo pipefail
venv=$1
repo=$(cd "$(dirname "$0")/.." && pwd)
work=$(mktemp -d "${TMPDIR:-/tmp}/fg_cli_smoke.XXXXXX")
trap 'rm -rf "$work"' EXIT
cd "$work"
export XDG_CACHE_HOME="$work/cache"  # no per-user Monocypher copy: the package must ship its own
"$venv/bin/python" - "$repo" <<'PY'
import sys
from pathlib import Path
import forestgen
from forestgen.core.paths import firmware_dir, templates_dir
repo = Path(sys.argv[1]).resolve()
for what, p in (("package", Path(forestgen.__file__)), ("templates", templates_dir()), ("firmware", firmware_dir())):
    print(f"{what}: {p}")
    if repo in Path(p).resolve().parents:
        sys.exit(f"{what} resolves into the checkout {repo}: the installed package is not self-contained")
PY
fg="$venv/bin/forestgen"
"$fg" train --out base.npz --subjects 2014001 2014004 2014007 --n-estimators 10 --max-depth 5 --quiet
"$fg" export base.npz --out export --name smoke
"$fg" verify export
"$fg" firmware export --subject 2014007
echo "cli smoke OK ($("$venv/bin/python" -c 'import forestgen; print(forestgen.__version__)'))"
