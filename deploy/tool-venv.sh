#!/usr/bin/env bash
# A pinned Python tool environment, outside the repository: $CACHE/venv-NAME, made from
# deploy/NAME-tools.lock (CPython 3.11 wheels only, no builds from source).
# CACHE = ${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight}, as for deploy/models.sh.
# Idempotent: the venv carries the SHA-256 of the lock file; when it matches, nothing is done.
# Usage: tool-venv.sh NAME CHECK — CHECK is a shell command (with $VENV set) that must succeed in a
# fresh venv, or the venv is removed again.
# Environment: FARSIGHT_CACHE, PYTHON (default python3; must be CPython 3.11).
set -euo pipefail

NAME=${1:?usage: tool-venv.sh NAME CHECK}
CHECK=${2:?usage: tool-venv.sh NAME CHECK}
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
CACHE=${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight}
PYTHON=${PYTHON:-python3}
LOCK=$HERE/$NAME-tools.lock
VENV=$CACHE/venv-$NAME
LOGS=$CACHE/logs
export VENV
export PIP_CACHE_DIR=$CACHE/downloads/pip-cache
export PIP_DISABLE_PIP_VERSION_CHECK=1

log() { printf '[%s-tools] %s\n' "$NAME" "$*" >&2; }
die() { printf '[%s-tools] ERROR: %s\n' "$NAME" "$*" >&2; exit 1; }

[ -f "$LOCK" ] || die "missing $LOCK"
mkdir -p "$CACHE" "$LOGS"
want=$(sha256sum "$LOCK" | cut -d' ' -f1)
if [ -x "$VENV/bin/python" ] && [ "$(cat "$VENV/.farsight-lock" 2>/dev/null)" = "$want" ]; then
  log "ok  $VENV"
  exit 0
fi
"$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' \
  || die "$PYTHON is not Python 3.11 (the pinned wheels are for CPython 3.11)"
log "creating venv $VENV (from $(basename "$LOCK"))"
rm -rf "$VENV"
"$PYTHON" -m venv "$VENV" || die "python -m venv $VENV failed"
"$VENV/bin/python" -m pip install -q --only-binary=:all: -r "$LOCK" >"$LOGS/venv-$NAME.log" 2>&1 \
  || { tail -n 30 "$LOGS/venv-$NAME.log" >&2; rm -rf "$VENV"; die "pip install into $VENV failed"; }
bash -c "$CHECK" || { rm -rf "$VENV"; die "the tools of $VENV do not run ($CHECK)"; }
printf '%s' "$want" >"$VENV/.farsight-lock"
log "ok  $VENV"
