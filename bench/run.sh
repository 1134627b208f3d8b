#!/usr/bin/env bash
# Full benchmark run (about 15 minutes on a 2-core machine; peers when installed): markdown to stdout, JSON beside.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m jaxcgt.bench --build-scaling --peers --json bench/results.json "$@"
