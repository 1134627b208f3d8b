#!/usr/bin/env bash
# Animated scenes at 1024x1024: per-frame rebuild, raycast and full fps (about 15 minutes on a
# 2-core machine). Markdown to stdout, JSON beside.
set -euo pipefail
cd "$(dirname "$0")/.."
python -m jaxcgt.bench --animated --json bench/results-animated.json "$@"
