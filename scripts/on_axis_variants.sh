#!/usr/bin/env bash
# The three 2-seed readings of the on-axis reference (docs/training.md), after the 5-seed run.
# Each trains to STOP steps on the 10 M learning-rate schedule and stays resumable:
#   wavefront-rl train --resume results/<name>   continues it to 10 M.
# Usage: bash scripts/on_axis_variants.sh [STOP]   (default 2000000)
set -euo pipefail
cd "$(dirname "$0")/.."
STOP=${1:-2000000}
for name in wide_action_scale small_action_scale noise_free_reward; do
  if [ -f "results/$name/checkpoint.json" ]; then
    .venv/bin/wavefront-rl train --resume "results/$name" --stop-at-steps "$STOP" --no-progress
  else
    .venv/bin/wavefront-rl train --config "$name" --output "results/$name" --stop-at-steps "$STOP" --no-progress
  fi
done
