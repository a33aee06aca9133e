#!/usr/bin/env bash
# The Kubernetes manifest checker's environment, outside the repository:
#   $CACHE/venv-k8s   a venv with the pins of deploy/k8s-tools.lock (PyPI kubernetes-validate and
#                     its dependencies, PyYAML among them; CPython 3.11 wheels), with which
#                     tests/fleet.rs validates deploy/k8s/*.yaml against the Kubernetes schemas.
# Made (idempotently) by deploy/tool-venv.sh; the check: the validator runs and PyYAML imports.
set -euo pipefail
HERE=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
exec bash "$HERE/tool-venv.sh" k8s '"$VENV/bin/kubernetes-validate" --version >/dev/null && "$VENV/bin/python" -c "import yaml"'
