#!/usr/bin/env bash
# One idempotent set-up for a fresh Debian 12 machine: system renderers + a project venv.
#   * EGL/OSMesa (MuJoCo, LIBERO) and Mesa >= 25 lavapipe Vulkan (SAPIEN, ManiSkill3) from
#     bookworm-backports -- Debian 12's own Mesa 22.3 lavapipe is rejected by SAPIEN.
#   * .venv with the CPU torch wheel and the project with every suite extra.
# Fast when everything is already there: each step checks before it acts.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
VENV=${IVLR_VENV:-$ROOT/.venv}
SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"

need_apt=0
for pkg in python3-venv libegl1 libgl1 libosmesa6 libvulkan1 libglib2.0-0; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt=1
done
lvp_version=$(dpkg-query -W -f='${Version}' mesa-vulkan-drivers 2>/dev/null || echo 0)
dpkg --compare-versions "$lvp_version" ge 25 || need_apt=1
if [ "$need_apt" = 1 ]; then
  echo "[setup] installing system renderers (EGL, OSMesa, Mesa 25 Vulkan)"
  src=/etc/apt/sources.list.d/bookworm-backports.sources
  if [ ! -f "$src" ] && ! grep -rqs "bookworm-backports" /etc/apt/sources.list /etc/apt/sources.list.d/; then
    $SUDO tee "$src" >/dev/null <<'SRC'
Types: deb
URIs: http://deb.debian.org/debian
Suites: bookworm-backports
Components: main
Signed-By: /usr/share/keyrings/debian-archive-keyring.gpg
SRC
  fi
  $SUDO apt-get update -qq
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    python3-venv libegl1 libgl1 libosmesa6 libvulkan1 libglib2.0-0 >/dev/null
  $SUDO env DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
    -t bookworm-backports mesa-vulkan-drivers >/dev/null
fi

stamp="$VENV/.ivlr-setup-stamp"
want=$(cat pyproject.toml scripts/setup.sh | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  exit 0
fi
echo "[setup] building $VENV"
# a half-made venv (e.g. created before python3-venv was there) has a python but no pip
"$VENV/bin/python" -m pip --version >/dev/null 2>&1 || { rm -rf "$VENV"; python3 -m venv "$VENV"; }
"$VENV/bin/python" -m pip install -q --upgrade "pip>=24"
# The CPU wheel lies on this disk; a plain 'torch' requirement would pull a multi-GB CUDA build.
"$VENV/bin/python" -m pip install -q "torch==2.13.0"
"$VENV/bin/python" -m pip install -q -e ".[all,distributed,test]"
echo "$want" > "$stamp"
