#!/usr/bin/env bash
# One-step setup on a fresh machine: system library for open3d, a .venv with torch and fastmvs.
# FASTMVS_TORCH selects the torch requirement: default "torch==2.13.0" (the CPU build on our CPU
# hosts); on a CUDA machine use e.g. FASTMVS_TORCH="torch" to take PyTorch's default CUDA build.
set -euo pipefail
cd "$(dirname "$0")"

# open3d needs libusb-1.0 at import time.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

[ -x .venv/bin/python ] || python3 -m venv .venv
.venv/bin/python -m pip install -q "${FASTMVS_TORCH:-torch==2.13.0}"
.venv/bin/python -m pip install -q -e ".[${FASTMVS_EXTRAS:-dev}]"
# the fused CPU kernels (C, built once per machine into ~/.cache/fastmvs; optional: without a
# C compiler fastmvs runs its slower pure-torch code)
.venv/bin/python -c "from fastmvs_cli.network import kernels; kernels.main()" || echo "note: fused CPU kernels not built; fastmvs will be slower"
echo "fastmvs is set up in $(pwd)/.venv (run: .venv/bin/fastmvs --help)"
