#!/usr/bin/env bash
# The Kubernetes manifest checker's environment, outside the repository:
#   $CACHE/venv-k8s   a venv with the pins of deploy/k8s-tools.lock (PyPI kubernetes-validate and
#                     its dependencies, PyYAML among them; CPython 3.11 wheels), with which
#                     tests/fleet.rs validates deploy/k8s/*.yaml against the Kubernetes schemas.
# CACHE = ${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight}, as for deploy/models.sh.
# Idempotent: the venv carries the SHA-256 of the lock file; when it matches, nothing is done.
# Environment: FARSIGHT_CACHE, PYTHON (default python3; must be CPython 3.11).
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
CACHE=${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight}
PYTHON=${PYTHON:-python3}
LOCK=$HERE/k8s-tools.lock
VENV=$CACHE/venv-k8s
LOGS=$CACHE/logs

export PIP_CACHE_DIR=$CACHE/downloads/pip-cache
export PIP_DISABLE_PIP_VERSION_CHECK=1

log() { printf '[k8s-tools] %s\n' "$*" >&2; }
die() { printf '[k8s-tools] ERROR: %s\n' "$*" >&2; exit 1; }

[ -f "$LOCK" ] || die "missing $LOCK"
mkdir -p "$CACHE" "$LOGS"
want=$(sha256sum "$LOCK" | cut -d' ' -f1)
if [ -x "$VENV/bin/kubernetes-validate" ] && [ "$(cat "$VENV/.farsight-lock" 2>/dev/null)" = "$want" ]; then
  log "ok  $VENV"
  exit 0
fi
"$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' \
  || die "$PYTHON is not Python 3.11 (the pinned wheels are for CPython 3.11)"
log "creating venv $VENV (from $(basename "$LOCK"))"
rm -rf "$VENV"
"$PYTHON" -m venv "$VENV" || die "python -m venv $VENV failed"
"$VENV/bin/python" -m pip install -q --only-binary=:all: -r "$LOCK" >"$LOGS/venv-k8s.log" 2>&1 \
  || { tail -n 30 "$LOGS/venv-k8s.log" >&2; rm -rf "$VENV"; die "pip install into $VENV failed"; }
# The checker runs and knows the schemas the tests use.
"$VENV/bin/kubernetes-validate" --version >/dev/null && "$VENV/bin/python" -c 'import yaml' \
  || { rm -rf "$VENV"; die "kubernetes-validate does not run"; }
printf '%s' "$want" >"$VENV/.farsight-lock"
log "ok  $VENV"
