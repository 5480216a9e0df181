#!/usr/bin/env bash
# mbmpc setup: installs what the build and the tests need on a fresh Debian 12 machine.
# Idempotent: every step checks first and skips what is already there.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$(pwd)
DEPS="$ROOT/.deps"
MUJOCO_VERSION=3.17.0

log() { printf 'setup: %s\n' "$*" >&2; }

# 1. Debian packages: LCM (library, lcm-gen, Java), libclang for bindgen, a JDK, Xvfb.
PKGS=(liblcm-dev liblcm-bin liblcm-java libclang-dev default-jdk-headless iproute2 util-linux)
missing=()
for p in "${PKGS[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  log "installing Debian packages: ${missing[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO=sudo
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
fi

# 2. MuJoCo from the PyPI wheel, unpacked (not pip-installed) into .deps/mujoco.
MJ="$DEPS/mujoco"
if [ ! -e "$MJ/lib/libmujoco.so.$MUJOCO_VERSION" ]; then
  log "fetching MuJoCo $MUJOCO_VERSION (PyPI wheel)"
  tmp=$(mktemp -d)
  python3 -m pip download -q --no-deps --only-binary=:all: --python-version 3.11 \
    --platform manylinux_2_28_x86_64 -d "$tmp" "mujoco==$MUJOCO_VERSION"
  mkdir -p "$tmp/x" "$MJ/lib"
  python3 -m zipfile -e "$tmp"/mujoco-*.whl "$tmp/x"
  cp "$tmp/x/mujoco/libmujoco.so.$MUJOCO_VERSION" "$MJ/lib/"
  rm -rf "$MJ/include"; cp -r "$tmp/x/mujoco/include" "$MJ/include"
  rm -rf "$tmp"
fi
ln -sf "libmujoco.so.$MUJOCO_VERSION" "$MJ/lib/libmujoco.so"

# 3. Python side of the tests: the PyPI lcm package (interop peer) and FMPy (FMU checks).
# The marker holds the requirements' hash, so that a changed list is installed again.
PYDEPS="$DEPS/python"
REQ_HASH=$(sha256sum scripts/requirements-test.txt | cut -d' ' -f1)
if [ "$(cat "$PYDEPS/.ok" 2>/dev/null)" != "$REQ_HASH" ]; then
  log "installing Python test dependencies into .deps/python"
  python3 -m pip install -q --upgrade --target "$PYDEPS" -r scripts/requirements-test.txt
  echo "$REQ_HASH" > "$PYDEPS/.ok"
fi
log "ok"
