#!/usr/bin/env bash
# Installs the system libraries that CPU-only simulation and video need:
#   - OSMesa/EGL for MuJoCo (robosuite) offscreen rendering,
#   - a software Vulkan device (Mesa lavapipe >= 24.3) for SAPIEN (ManiSkill3),
#   - FFmpeg libraries for torchcodec / video encoding.
# Safe to run twice: it installs only what is missing. Needs root (or sudo).
set -euo pipefail

SUDO=""
if [ "$(id -u)" -ne 0 ]; then
  if command -v sudo >/dev/null 2>&1; then SUDO="sudo"; else
    echo "setup_system: not root and no sudo; install these yourself: libosmesa6 libegl1 libegl-mesa0 libgl1 ffmpeg libvulkan1 mesa-vulkan-drivers(>=24.3)" >&2
    exit 0
  fi
fi
if ! command -v apt-get >/dev/null 2>&1; then
  echo "setup_system: no apt-get; install OSMesa/EGL, FFmpeg and a Vulkan driver (Mesa >= 24.3 lavapipe) with your package manager." >&2
  exit 0
fi

have() { dpkg-query -W -f='${Status}' "$1" 2>/dev/null | grep -q "install ok installed"; }
mesa_vk_version() { dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true; }

base_pkgs=(libosmesa6 libegl1 libegl-mesa0 libgl1 libglu1-mesa ffmpeg libvulkan1 vulkan-tools)
missing=()
for p in "${base_pkgs[@]}"; do have "$p" || missing+=("$p"); done

codename=$(. /etc/os-release && echo "${VERSION_CODENAME:-}")
need_backports=0
v=$(mesa_vk_version)
if [ -z "$v" ] || dpkg --compare-versions "$v" lt 24.3; then
  if [ "$codename" = "bookworm" ]; then need_backports=1; else missing+=(mesa-vulkan-drivers); fi
fi

if [ ${#missing[@]} -eq 0 ] && [ $need_backports -eq 0 ]; then
  echo "setup_system: all system packages present"
  exit 0
fi

if [ $need_backports -eq 1 ] && ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
  # SAPIEN needs VK_KHR_external_semaphore_fd, which lavapipe has only from Mesa 24.3;
  # Debian 12 ships 22.3, so take Mesa from the backports suite of the mirror already in use.
  mirror=$( (grep -rhoE "https?://[^ ]+/debian/?( |$)" /etc/apt/sources.list /etc/apt/sources.list.d/ 2>/dev/null || true) | head -n1 | tr -d ' ')
  mirror=${mirror:-http://deb.debian.org/debian}
  echo "setup_system: adding bookworm-backports from $mirror"
  printf 'Types: deb\nURIs: %s\nSuites: bookworm-backports\nComponents: main\nSigned-By: /usr/share/keyrings/debian-archive-keyring.gpg\n' "$mirror" \
    | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.sources >/dev/null
fi

export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -qq
if [ ${#missing[@]} -gt 0 ]; then
  echo "setup_system: installing ${missing[*]}"
  $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi
if [ $need_backports -eq 1 ]; then
  echo "setup_system: installing mesa-vulkan-drivers from bookworm-backports"
  $SUDO apt-get install -y -qq --no-install-recommends -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
fi
echo "setup_system: done (mesa-vulkan-drivers $(mesa_vk_version))"
