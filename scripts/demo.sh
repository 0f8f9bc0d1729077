#!/usr/bin/env bash
# The demo: set up (if needed), then run the whole chain on the default built-in scene.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh"
exec "${IAAO_VENV:-$root/.venv}/bin/iaao-twin" demo "$@"
