#!/usr/bin/env bash
# Scale-out at 1024x1024: one frame on 1 vs 2 host devices (raycast and full), tile
# assignments, load imbalance on 2..64 devices, and the Dask farm (512x512 full frames) with
# 1 vs 2 workers (about 10 minutes on a 2-core machine; needs the farm extra). Markdown to
# stdout, JSON beside.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m jaxcgt.bench --scale --json bench/results-scale.json "$@"
