#!/usr/bin/env bash
# Issue 39 baselines: the reference planners (default parameters, not tuned) on the harder
# levels, rigid backend. Usage: experiments/levels_baselines.sh [TRIALS] [OUT_DIR]
set -euo pipefail
trials="${1:-200}"
out="${2:-experiments/results/levels}"
for planner in lidar privileged; do
  python -m mjxnav.evaluate --planner "$planner" --backend rigid --scenarios clutter,narrow \
    --trials "$trials" --seed 0 --no-figures --out "$out/$planner"
done
