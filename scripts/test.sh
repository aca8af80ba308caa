#!/usr/bin/env bash
# Run the whole test suite in the project's own environment (created on first use).
set -euo pipefail
repo="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
source "$repo/scripts/setup_env.sh"
cd "$repo"
exec python -m pytest -q "$@"
