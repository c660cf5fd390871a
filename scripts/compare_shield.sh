#!/usr/bin/env bash
# MARL-HSS against the unsafe baseline on one scenario (docs/results.md): train both, evaluate each best checkpoint
# on the 100 held-out seeds, plot both curves, and print the wall time split from the runs' TensorBoard scalars.
#   bash scripts/compare_shield.sh [SCENARIO=moderate] [EPISODES=2000] [OUT=runs/compare] [WORKERS=2]
set -euo pipefail
scenario=${1:-moderate}; episodes=${2:-2000}; out=${3:-runs/compare}; workers=${4:-2}
cli=(python -m marl_hss_sumo.cli)
for shield in hss none; do
    run="$out/$scenario-$shield"
    [ -f "$run/checkpoints/last.pt" ] || "${cli[@]}" train --scenario "$scenario" --shield "$shield" \
        --episodes "$episodes" --workers "$workers" --out "$out" --name "$scenario-$shield"
    "${cli[@]}" evaluate "$run" --workers "$workers" --json > "$out/eval-$shield.json"
done
"${cli[@]}" plot "$out/$scenario-hss" "$out/$scenario-none" --out "$out/training_$scenario.png"
python - "$out/$scenario-hss/tb" <<'PY'
import sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
events = EventAccumulator(sys.argv[1])
events.Reload()
for tag in ("perf/rollout_s", "perf/update_s", "perf/eval_s"):
    print(f"{tag}: {sum(e.value for e in events.Scalars(tag)):.1f} s")
PY
