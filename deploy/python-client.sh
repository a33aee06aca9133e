#!/usr/bin/env bash
# The Python example client's environment (examples/python/), outside the repository:
#   $CACHE/venv-client     a venv with the pins of examples/python/requirements.lock
#                          (grpcio, grpcio-tools, protobuf, numpy, pillow; CPython 3.11 wheels)
#   $CACHE/python-stubs    farsight/v1/perception_pb2{,_grpc}.py(i), generated from
#                          proto/farsight/v1/perception.proto by grpcio-tools (never committed)
# CACHE = ${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight}, as for deploy/models.sh.
# Idempotent: the venv carries the SHA-256 of the lock file, the stubs that of the lock file and
# the .proto; when both match, nothing is done (well under a second).
# Environment: FARSIGHT_CACHE, PYTHON (default python3; must be CPython 3.11).
set -euo pipefail

HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
ROOT=$(cd "$HERE/.." && pwd)
CACHE=${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight}
PYTHON=${PYTHON:-python3}
LOCK=$ROOT/examples/python/requirements.lock
PROTO_ROOT=$ROOT/proto
PROTO=farsight/v1/perception.proto
VENV=$CACHE/venv-client
STUBS=$CACHE/python-stubs
LOGS=$CACHE/logs

export PIP_CACHE_DIR=$CACHE/downloads/pip-cache
export PIP_DISABLE_PIP_VERSION_CHECK=1

log() { printf '[python-client] %s\n' "$*" >&2; }
die() { printf '[python-client] ERROR: %s\n' "$*" >&2; exit 1; }
sha() { sha256sum "$1" | cut -d' ' -f1; }

[ -f "$LOCK" ] || die "missing $LOCK"
[ -f "$PROTO_ROOT/$PROTO" ] || die "missing $PROTO_ROOT/$PROTO"
mkdir -p "$CACHE" "$LOGS"

# ---- venv ------------------------------------------------------------------------------
want_venv=$(sha "$LOCK")
if [ -x "$VENV/bin/python" ] && [ "$(cat "$VENV/.farsight-lock" 2>/dev/null)" = "$want_venv" ]; then
  log "ok  $VENV"
else
  "$PYTHON" -c 'import sys; sys.exit(sys.version_info[:2] != (3, 11))' \
    || die "$PYTHON is not Python 3.11 (the pinned wheels are for CPython 3.11)"
  log "creating venv $VENV (from $(basename "$LOCK"))"
  rm -rf "$VENV"
  "$PYTHON" -m venv "$VENV" || die "python -m venv $VENV failed"
  "$VENV/bin/python" -m pip install -q --only-binary=:all: -r "$LOCK" >"$LOGS/venv-client.log" 2>&1 \
    || { tail -n 30 "$LOGS/venv-client.log" >&2; rm -rf "$VENV"; die "pip install into $VENV failed"; }
  printf '%s' "$want_venv" >"$VENV/.farsight-lock"
  log "ok  $VENV"
fi

# ---- stubs -----------------------------------------------------------------------------
want_stubs="$(sha "$LOCK") $(sha "$PROTO_ROOT/$PROTO")"
if [ -f "$STUBS/farsight/v1/perception_pb2_grpc.py" ] \
   && [ "$(cat "$STUBS/.farsight-stamp" 2>/dev/null)" = "$want_stubs" ]; then
  log "ok  $STUBS"
  exit 0
fi
log "generating stubs from $PROTO into $STUBS"
tmp=$(mktemp -d "$CACHE/python-stubs.tmp.XXXXXX")
trap 'rm -rf "$tmp"' EXIT
"$VENV/bin/python" -m grpc_tools.protoc -I "$PROTO_ROOT" \
  --python_out="$tmp" --pyi_out="$tmp" --grpc_python_out="$tmp" "$PROTO" \
  || die "grpc_tools.protoc failed on $PROTO"
# Import check: the generated modules load with the pinned protobuf/grpcio runtime.
PYTHONPATH=$tmp PYTHONDONTWRITEBYTECODE=1 "$VENV/bin/python" -c \
  'from farsight.v1 import perception_pb2, perception_pb2_grpc; perception_pb2_grpc.PerceptionStub' \
  || die "the generated stubs do not import"
chmod 0755 "$tmp"
printf '%s' "$want_stubs" >"$tmp/.farsight-stamp"
rm -rf "$STUBS"
mv "$tmp" "$STUBS"
log "ok  $STUBS"
