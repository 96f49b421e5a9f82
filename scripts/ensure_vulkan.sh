#!/usr/bin/env bash
# Make sure a Vulkan driver that SAPIEN 3 accepts is installed (idempotent).
# ManiSkill3 needs Vulkan even for state-only simulation; on a CPU machine that is
# Mesa's lavapipe, and only Mesa >= 24 works (Debian 12's stock 22.3 does not).
set -euo pipefail

mesa_ok() {
  # lavapipe ICD present and Mesa >= 24
  local v
  v=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || true)
  [ -n "$v" ] || return 1
  local major=${v%%.*}; major=${major#*:}
  [ "$major" -ge 24 ] 2>/dev/null
}

if command -v nvidia-smi >/dev/null 2>&1 && nvidia-smi -L >/dev/null 2>&1; then
  echo "ensure_vulkan: NVIDIA GPU found; using its Vulkan driver (install the NVIDIA Vulkan ICD if SAPIEN cannot find a device)."
  exit 0
fi

if ! command -v dpkg-query >/dev/null 2>&1 || [ ! -r /etc/os-release ]; then
  echo "ensure_vulkan: not a Debian system. Install Mesa >= 24 with the lavapipe Vulkan driver" >&2
  echo "  (e.g. 'mesa-vulkan-drivers' / 'vulkan-swrast'), or use a machine with an NVIDIA GPU." >&2
  exit 0
fi

if mesa_ok; then
  echo "ensure_vulkan: mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers) is installed."
  exit 0
fi

. /etc/os-release
SUDO=""; [ "$(id -u)" -eq 0 ] || SUDO="sudo"
case "${VERSION_CODENAME:-}" in
  bookworm)
    if ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
      echo "deb http://deb.debian.org/debian bookworm-backports main" | $SUDO tee /etc/apt/sources.list.d/bookworm-backports.list >/dev/null
    fi
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq -t bookworm-backports mesa-vulkan-drivers libvulkan1 >/dev/null
    ;;
  trixie|forky|sid)
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq mesa-vulkan-drivers libvulkan1 >/dev/null
    ;;
  *)
    echo "ensure_vulkan: Debian/Ubuntu '${VERSION_CODENAME:-?}' is not handled automatically." >&2
    echo "  Install Mesa >= 24 with the lavapipe Vulkan driver (mesa-vulkan-drivers) and libvulkan1." >&2
    exit 0
    ;;
esac
if mesa_ok; then
  echo "ensure_vulkan: installed mesa-vulkan-drivers $(dpkg-query -W -f='${Version}' mesa-vulkan-drivers)."
else
  echo "ensure_vulkan: could not install Mesa >= 24; ManiSkill will fail to find a Vulkan device." >&2
  exit 1
fi
