#!/usr/bin/env bash
# farsight set-up for a fresh Debian 12 machine. Idempotent: a second run with everything present
# takes seconds. Installs
#   1. the system packages the build needs (OpenCV 4.6 dev, clang/libclang for the opencv crate's
#      binding generator, protoc, pkg-config, SQLite);
#   2. ONNX Runtime's shared library, the three models and two test photos into
#      ${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight} (deploy/models.sh; SHA-256 checked).
# Needs a Rust toolchain (cargo), python3 (CPython 3.11) with pip and venv, and node/npm.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
log() { printf '[setup] %s\n' "$*" >&2; }

APT_PACKAGES=(libopencv-dev clang libclang-dev protobuf-compiler pkg-config libsqlite3-dev python3-venv)

missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  log "installing system packages: ${missing[*]}"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
else
  log "system packages present"
fi

for tool in cargo python3 npm; do
  command -v "$tool" >/dev/null || { log "ERROR: $tool is not on PATH"; exit 1; }
done

bash "$HERE/models.sh"
log "done"
