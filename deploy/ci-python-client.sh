#!/usr/bin/env bash
# CI step (called by .ci/run after `cargo test`): start the real sidecar on ephemeral loopback
# ports, replay every frame of the KITTI sample folder through it with the Python example client
# (examples/python/farsight_client.py, DetectStream), check that each frame got exactly one
# answer and that the sidecar's metrics counted them, then stop it with SIGTERM (it must exit 0).
# Needs deploy/setup.sh to have run (venv-client and stubs in the cache). Without the KITTI
# sample (../shared/data/kitti/object, or $FARSIGHT_SHARED_DATA/kitti/object) it says SKIPPED (also
# into $FARSIGHT_SKIP_LOG when set).
set -euo pipefail

ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
cd "$ROOT"
CACHE=${FARSIGHT_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/farsight}
PY=$CACHE/venv-client/bin/python
KITTI=${FARSIGHT_SHARED_DATA:-$ROOT/../shared/data}/kitti/object
MODE=${FARSIGHT_CLIENT_MODE:-dynamic}
CAMERA=python-ci

log() { printf '[python-client-ci] %s\n' "$*" >&2; }
die() { printf '[python-client-ci] FAILED: %s\n' "$*" >&2; exit 1; }

if [ ! -d "$KITTI/image_2" ]; then
  line="SKIPPED deploy/ci-python-client.sh: needs the KITTI sample at $KITTI, which is absent on this machine"
  log "$line"
  # .ci/run reads this file (it fails the run when the shared data is present).
  if [ -n "${FARSIGHT_SKIP_LOG:-}" ]; then printf '%s\n' "$line" >>"$FARSIGHT_SKIP_LOG"; fi
  exit 0
fi
if [ ! -x "$PY" ] || [ ! -f "$CACHE/python-stubs/farsight/v1/perception_pb2_grpc.py" ]; then
  die "no client venv/stubs in $CACHE (run deploy/setup.sh)"
fi

start=$SECONDS
# Up to date after `cargo test` (which builds the binary for the CLI tests): a no-op then.
cargo build --quiet --bin farsight
BIN=$ROOT/target/debug/farsight

TMP=$(mktemp -d "${TMPDIR:-/tmp}/farsight-pyclient.XXXXXX")
SERVER_PID=""
cleanup() {
  if [ -n "$SERVER_PID" ] && kill -0 "$SERVER_PID" 2>/dev/null; then
    kill -TERM "$SERVER_PID" 2>/dev/null || true
    wait "$SERVER_PID" 2>/dev/null || true
  fi
  rm -rf "$TMP"
}
trap cleanup EXIT

"$BIN" serve --grpc-addr 127.0.0.1:0 --http-addr 127.0.0.1:0 >"$TMP/server.out" 2>"$TMP/server.err" &
SERVER_PID=$!

# Ready line: "farsight serving grpc=ADDR http=ADDR" (after every worker loaded its models).
GRPC="" HTTP=""
for _ in $(seq 1 240); do
  if line=$(grep -m1 '^farsight serving ' "$TMP/server.out" 2>/dev/null); then
    GRPC=$(sed -n 's/.* grpc=\([^ ]*\).*/\1/p' <<<"$line")
    HTTP=$(sed -n 's/.* http=\([^ ]*\).*/\1/p' <<<"$line")
    break
  fi
  kill -0 "$SERVER_PID" 2>/dev/null || { tail -n 20 "$TMP/server.err" >&2; die "farsight serve exited during start-up"; }
  sleep 0.5
done
if [ -z "$GRPC" ] || [ -z "$HTTP" ]; then
  tail -n 20 "$TMP/server.err" >&2
  die "farsight serve not ready within 120 s"
fi
log "farsight serving grpc=$GRPC http=$HTTP ($((SECONDS - start)) s)"

mapfile -t IDS < <(find "$KITTI/image_2" -maxdepth 1 -name '*.png' -printf '%f\n' | sed 's/\.png$//' | sort)
N=${#IDS[@]}
[ "$N" -gt 0 ] || die "no frames in $KITTI/image_2"

t=$SECONDS
PYTHONDONTWRITEBYTECODE=1 "$PY" examples/python/farsight_client.py \
    --server "$GRPC" --kitti "$KITTI" --mode "$MODE" --camera-id "$CAMERA" >"$TMP/client.out" 2>"$TMP/client.err" \
  || { cat "$TMP/client.err" >&2; die "the Python client failed"; }
cat "$TMP/client.err" >&2
log "client: $N frames in $((SECONDS - t)) s (mode $MODE)"

# One result line per frame, in order, each naming its frame.
mapfile -t GOT < <("$PY" -c '
import json, sys
for line in sys.stdin:
    print(json.loads(line)["frame"])' <"$TMP/client.out")
[ "${GOT[*]}" = "${IDS[*]}" ] || { cat "$TMP/client.out" >&2; die "expected one result per frame (${IDS[*]}), got: ${GOT[*]}"; }
head -n 3 "$TMP/client.out" >&2

# The sidecar counted them: farsight_frames_total{camera="python-ci"} summed over modes.
COUNTED=$("$PY" - "$HTTP" "$CAMERA" <<'PYEOF'
import sys, urllib.request
text = urllib.request.urlopen(f"http://{sys.argv[1]}/metrics", timeout=10).read().decode()
print(int(sum(float(l.rsplit(" ", 1)[1]) for l in text.splitlines()
              if l.startswith("farsight_frames_total{") and f'camera="{sys.argv[2]}"' in l)))
PYEOF
)
[ "$COUNTED" = "$N" ] || die "farsight_frames_total{camera=\"$CAMERA\"} = $COUNTED, expected $N"

# Graceful stop: SIGTERM, exit 0.
kill -TERM "$SERVER_PID"
rc=0
wait "$SERVER_PID" || rc=$?
SERVER_PID=""
[ "$rc" -eq 0 ] || { tail -n 20 "$TMP/server.err" >&2; die "farsight serve exited $rc after SIGTERM"; }
log "ok: $N/$N frames answered, counted in /metrics; server stopped cleanly ($((SECONDS - start)) s in all)"
