#!/usr/bin/env bash
# farsight set-up for a fresh Debian 12 machine. Idempotent: a second run with everything present
# takes seconds. Installs
#   1. the system packages the build needs (OpenCV 4.6 dev, clang/libclang for the opencv crate's
#      binding generator, protoc, pkg-config, SQLite; DejaVu Sans for the report charts);
#   2. ONNX Runtime's shared library, the three models and two test photos into
#      ${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight} (deploy/models.sh; SHA-256 checked);
#   3. Debian's `prometheus` package (the `prometheus` and `promtool` binaries for
#      tests/prometheus.rs; its system service is kept from running, see below);
#   4. the Python client's venv and gRPC stubs into the same cache (deploy/python-client.sh), and
#      the Kubernetes manifest checker's venv (deploy/k8s-tools.sh: kubernetes-validate).
# FARSIGHT_SETUP_SKIP_PROMETHEUS=1 skips step 3 and FARSIGHT_SETUP_SKIP_CLIENT=1 step 4 (the
# container build, deploy/Dockerfile, needs neither).
# Needs a Rust toolchain (cargo), python3 (CPython 3.11) with pip and venv, and node/npm.
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
log() { printf '[setup] %s\n' "$*" >&2; }

# fonts-dejavu-core: the TrueType font the report charts of `farsight replay`/`eval --out` draw text with.
APT_PACKAGES=(libopencv-dev clang libclang-dev protobuf-compiler pkg-config libsqlite3-dev python3-venv fonts-dejavu-core)
# Debian's prometheus (2.42) brings `prometheus` and `promtool`. Only the tests use it.
[ "${FARSIGHT_SETUP_SKIP_PROMETHEUS:-0}" = 1 ] || APT_PACKAGES+=(prometheus)

missing=()
for p in "${APT_PACKAGES[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ ${#missing[@]} -gt 0 ]; then
  SUDO=""
  [ "$(id -u)" -eq 0 ] || SUDO="sudo"
  log "installing system packages: ${missing[*]}"
  # The prometheus package would start a system service listening on :9090. Nothing here
  # wants it (tests start their own on a free loopback port), so forbid service starts while
  # installing (policy-rc.d, honoured by invoke-rc.d and deb-systemd-invoke) where no policy
  # is in place already (container images usually have one that forbids everything).
  own_policy=""
  trap '[ -z "$own_policy" ] || $SUDO rm -f /usr/sbin/policy-rc.d' EXIT
  if [ ! -e /usr/sbin/policy-rc.d ]; then
    printf '#!/bin/sh\n# temporary, written by farsight deploy/setup.sh\nexit 101\n' | $SUDO tee /usr/sbin/policy-rc.d >/dev/null
    $SUDO chmod 0755 /usr/sbin/policy-rc.d
    own_policy=1
  fi
  rc=0
  { $SUDO apt-get update -qq \
    && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null; } || rc=$?
  [ -z "$own_policy" ] || $SUDO rm -f /usr/sbin/policy-rc.d
  own_policy=""
  [ "$rc" -eq 0 ] || { log "ERROR: apt-get install failed ($rc)"; exit "$rc"; }
  # ... and keep it from starting at the next boot (systemd machines only).
  if [[ " ${missing[*]} " == *" prometheus "* ]] && [ -d /run/systemd/system ]; then
    $SUDO systemctl disable --now prometheus.service >/dev/null 2>&1 || true
    log "disabled the system prometheus.service (farsight's tests run their own)"
  fi
else
  log "system packages present"
fi

for tool in cargo python3 npm; do
  command -v "$tool" >/dev/null || { log "ERROR: $tool is not on PATH"; exit 1; }
done

bash "$HERE/models.sh"
[ "${FARSIGHT_SETUP_SKIP_CLIENT:-0}" = 1 ] || bash "$HERE/python-client.sh"
[ "${FARSIGHT_SETUP_SKIP_CLIENT:-0}" = 1 ] || bash "$HERE/k8s-tools.sh"
log "done"
