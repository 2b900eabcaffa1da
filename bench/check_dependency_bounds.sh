#!/usr/bin/env bash
# Issue 17.7: run tests/test_bad_inputs.py and tests/test_scene.py with the lowest and the newest
# typer and pycolmap that pyproject.toml allows (not run in CI: it installs from the registry).
#
#   bash bench/check_dependency_bounds.sh [BASE_PYTHON_ENV]
#
# BASE_PYTHON_ENV (default: .venv, or $VIRTUAL_ENV) is an environment with everything else
# installed (torch, opencv, open3d, ...): each test venv sees its site-packages through a .pth
# file, and gets its own typer and pycolmap installed on top (its own site-packages come first), plus
# a `fastmvs` console script for this checkout. Prints one line per bound and exits non-zero if
# either run fails. Edit LOW/HIGH when the bounds in pyproject.toml change.
set -euo pipefail
cd "$(dirname "$0")/.."
BASE=${1:-${VIRTUAL_ENV:-.venv}}
PY="$BASE/bin/python"
LOW=("typer==0.29.0" "pycolmap==4.2.0")          # the lower bounds in pyproject.toml
HIGH=("typer>=0.29,<1" "pycolmap>=4.2,<5")       # the newest the upper bounds allow
SITE=$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
status=0
for bound in low high; do
    env="$WORK/$bound"
    "$PY" -m venv --without-pip "$env"
    own=$("$env/bin/python" -c 'import sysconfig; print(sysconfig.get_paths()["purelib"])')
    echo "$SITE" > "$own/zz_base_env.pth"               # after the venv's own packages
    if [ "$bound" = low ]; then specs=("${LOW[@]}"); else specs=("${HIGH[@]}"); fi
    "$PY" -m pip install -q --no-deps --upgrade --target "$own" "${specs[@]}" >"$WORK/$bound.pip" 2>&1 ||
        { echo "$bound: pip install ${specs[*]} failed:"; tail -5 "$WORK/$bound.pip"; status=1; continue; }
    printf '#!%s\nfrom fastmvs_cli.cli import main\nmain()\n' "$env/bin/python" > "$env/bin/fastmvs"
    chmod +x "$env/bin/fastmvs"
    got=$("$env/bin/python" -c 'import typer, pycolmap; print(f"typer {typer.__version__}, pycolmap {pycolmap.__version__}")')
    if PYTHONPATH="$PWD" "$env/bin/python" -m pytest -q -p no:cacheprovider tests/test_bad_inputs.py tests/test_scene.py \
            >"$WORK/$bound.log" 2>&1; then
        echo "$bound ($got): $(tail -1 "$WORK/$bound.log")"
    else
        echo "$bound ($got): FAILED: $(tail -1 "$WORK/$bound.log")"
        grep -E '^(FAILED|ERROR)' "$WORK/$bound.log" | head -20 || true
        status=1
    fi
done
exit $status
