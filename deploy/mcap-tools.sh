#!/usr/bin/env bash
# The recording tools' environment, outside the repository:
#   $CACHE/venv-mcap   a venv with the pins of deploy/mcap-tools.lock (PyPI mcap, mcap-ros2-support,
#                      foxglove-sdk, foxglove-schemas-protobuf; CPython 3.11 wheels), with which
#                      tests/recordings.rs writes ROS 2 and Foxglove recordings and reads outputs back.
# Made (idempotently) by deploy/tool-venv.sh; the check: the writers and readers the tests use import.
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
exec bash "$HERE/tool-venv.sh" mcap '"$VENV/bin/python" -c "import mcap.reader, mcap_ros2.writer, foxglove, foxglove_schemas_protobuf.ImageAnnotations_pb2"'
