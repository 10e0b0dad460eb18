#!/usr/bin/env bash
# The compose deployment on a real Docker engine (docs/deployment.md): build, up, every UAV flies one secure
# command, the logs, traces, secrets and exit codes checked, down.  Options: scripts/compose_check.py --help.
# Needs a Docker engine and the compose v2 CLI; not part of the pytest suite (CI has no engine).
set -euo pipefail
cd "$(dirname "$0")/.."
exec "${PYTHON:-python3}" scripts/compose_check.py "$@"
