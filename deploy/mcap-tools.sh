#!/usr/bin/env bash
# The recording tools' environment, outside the repository:
#   $CACHE/venv-mcap   a venv with the pins of deploy/mcap-tools.lock (PyPI mcap, mcap-ros2-support,
#                      foxglove-sdk, foxglove-schemas-protobuf; CPython 3.11 wheels), with which
#                      tests/recordings.rs writes ROS 2 and Foxglove recordings and reads outputs back.
# CACHE = ${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight}, as for deploy/models.sh.
# Idempotent: the venv carries the SHA-256 of the lock file; when it matches, nothing is done.
# Environment: FARSIGHT_CACHE, PYTHON (default python3; must be CPython 3.11).
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
CACHE=${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight}
PYTHON=${PYTHON:-python3}
LOCK=$HERE/mcap-tools.lock
VENV=$CACHE/venv-mcap
LOGS=$CACHE/logs

export PIP_CACHE_DIR=$CACHE/downloads/pip-cache
export PIP_DISABLE_PIP_VERSION_CHECK=1

log() { printf '[mcap-tools] %s\n' "$*" >&2; }
die() { printf '[mcap-tools] ERROR: %s\n' "$*" >&2; exit 1; }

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
"$VENV/bin/python" -m pip install -q --only-binary=:all: -r "$LOCK" >"$LOGS/venv-mcap.log" 2>&1 \
  || { tail -n 30 "$LOGS/venv-mcap.log" >&2; rm -rf "$VENV"; die "pip install into $VENV failed"; }
# Import check: the writers and readers the tests use load.
"$VENV/bin/python" -c 'import mcap.reader, mcap_ros2.writer, foxglove, foxglove_schemas_protobuf.ImageAnnotations_pb2' \
  || { rm -rf "$VENV"; die "the recording tools do not import"; }
printf '%s' "$want" >"$VENV/.farsight-lock"
log "ok  $VENV"
