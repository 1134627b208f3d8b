#!/usr/bin/env bash
# Full benchmark run (about 10 minutes on a 2-core machine): markdown to stdout, JSON beside.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m jaxcgt.bench --build-scaling --json bench/results.json "$@"
