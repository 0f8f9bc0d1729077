#!/usr/bin/env bash
# Creates or refreshes everything iaao-twin needs on a Debian 12 machine (run as root for apt):
# system packages (Vulkan loader, Mesa 25 lavapipe for CPU rendering in SAPIEN, OSMesa/EGL for MuJoCo
# offscreen, libusb for open3d), then the virtual environment .venv with torch (CPU) installed first and
# alone, then the project. Safe to run again: it only installs what is missing.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${IAAO_VENV:-$root/.venv}"
log() { printf '[setup] %s\n' "$*" >&2; }

need_apt=()
for pkg in libvulkan1 libusb-1.0-0 libosmesa6 libegl1 libgl1 libglib2.0-0 libgomp1; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "ok installed" || need_apt+=("$pkg")
done
mesa_ver="$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)"
need_mesa=1
if [[ -n "$mesa_ver" ]] && dpkg --compare-versions "$mesa_ver" ge 25; then need_mesa=0; fi

if (( ${#need_apt[@]} )) || (( need_mesa )); then
  if [[ $(id -u) -ne 0 ]]; then
    log "missing system packages: ${need_apt[*]} mesa-vulkan-drivers>=25; run this script as root (apt-get)"
    exit 1
  fi
  export DEBIAN_FRONTEND=noninteractive
  # SAPIEN 3 needs Vulkan's descriptorBindingPartiallyBound: Debian 12's lavapipe (Mesa 22) lacks it,
  # bookworm-backports' Mesa 25 has it. Backports are pinned low by apt, so only what we ask for comes.
  src=/etc/apt/sources.list.d/bookworm-backports.sources
  if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    log "adding Debian bookworm-backports (for Mesa 25 lavapipe)"
    printf 'Types: deb\nURIs: http://deb.debian.org/debian\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' > "$src"
  fi
  log "apt-get install ${need_apt[*]} mesa-vulkan-drivers (backports)"
  apt-get update -qq
  apt-get install -y -qq --no-install-recommends "${need_apt[@]}" >/dev/null
  if (( need_mesa )); then
    apt-get install -y -qq --no-install-recommends -t bookworm-backports mesa-vulkan-drivers >/dev/null
  fi
fi

if [[ ! -x "$venv/bin/python" ]]; then
  log "creating virtual environment $venv"
  python3.11 -m venv "$venv" 2>/dev/null || python3 -m venv "$venv"
fi
py="$venv/bin/python"
stamp="$venv/.iaao-installed"
want="$(sha256sum "$root/pyproject.toml" | cut -c1-16)"
if [[ ! -f "$stamp" ]] || [[ "$(cat "$stamp")" != "$want" ]] || ! "$py" -c "import torch, sapien, iaao_twin" 2>/dev/null; then
  "$py" -m pip install -q --upgrade pip
  if ! "$py" -c "import torch, sys; sys.exit(torch.__version__ != '2.13.0+cpu')" 2>/dev/null; then
    log "installing torch 2.13.0 (CPU) alone, first"
    "$py" -m pip install -q "torch==2.13.0"
  fi
  log "installing iaao-twin and its pinned dependencies"
  "$py" -m pip install -q -e "$root[test]"
  "$py" -m pip check >/dev/null || { log "pip check failed:"; "$py" -m pip check; exit 1; }
  echo "$want" > "$stamp"
fi
log "ready: $venv"
