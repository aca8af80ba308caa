#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment in .venv and install velvet with its test
# extras. Installs Debian's libusb-1.0-0 when open3d cannot find it (needs root; otherwise says how).
# Usage: source scripts/setup_env.sh   (or bash scripts/setup_env.sh; both leave .venv ready)
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${VELVET_VENV:-$repo/.venv}"
python="${PYTHON:-python3}"

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
    if [ "$(id -u)" = "0" ] && command -v apt-get >/dev/null; then
        echo "[setup] installing Debian's libusb-1.0-0 (open3d needs it to import)"
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libusb-1.0-0 >/dev/null
    else
        echo "[setup] open3d needs the system library libusb-1.0 and this user cannot install it." >&2
        echo "        Ask an administrator to run: sudo apt-get install libusb-1.0-0" >&2
        exit 1
    fi
fi

if [ ! -x "$venv/bin/python" ]; then
    echo "[setup] creating virtual environment $venv"
    "$python" -m venv "$venv"
fi
stamp="$venv/.velvet-installed"
# Reinstall only when the dependency list changed: a fresh install takes minutes (open3d, rerun).
if [ ! -f "$stamp" ] || ! cmp -s "$repo/pyproject.toml" "$stamp"; then
    echo "[setup] installing velvet and its dependencies into $venv (first time: a few minutes)"
    "$venv/bin/python" -m pip install -q --upgrade pip
    "$venv/bin/python" -m pip install -q -e "$repo[test]"
    cp "$repo/pyproject.toml" "$stamp"
fi
export PATH="$venv/bin:$PATH"
