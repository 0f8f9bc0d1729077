#!/usr/bin/env bash
# The test suite: set up (if needed), then run every test. Fails loudly when no test ran.
set -uo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
bash "$root/scripts/setup.sh" || exit 1
cd "$root"
export HF_HUB_OFFLINE=1
"${IAAO_VENV:-$root/.venv}/bin/python" -m pytest "$@"
rc=$?
if [[ $rc -eq 5 ]]; then echo "ERROR: pytest collected no tests" >&2; exit 1; fi
exit $rc
