#!/usr/bin/env bash
# Greedy evaluation of every run's final checkpoint, and of hover / nearest, on the same 16 fresh
# worlds (--seed 1000000), two evaluations at a time. Output: one `pfdrl evaluate --json` file per
# run in OUT. Needs the run directories (their logs hold
# the checkpoints), so it runs after `pfdrl compare`, not from docs/results.
#   scripts/greedy_eval.sh OUT RUNS_DIR... ; python scripts/greedy_table.py OUT
set -euo pipefail
out=$1; shift
mkdir -p "$out"
export OUT=$out
ev() {
  local d=$1 name
  name=$(echo "$d" | sed 's|^runs/||; s|/|_|g')
  [ -s "$OUT/$name.json" ] && return 0
  OMP_NUM_THREADS=1 pfdrl evaluate "$d" --episodes 16 --seed 1000000 --record summary \
    --out "$(mktemp -d)/eval" --json > "$OUT/$name.json"
}
export -f ev
for d in "$@"; do
  for sc in $(find "$d" -name results.json -printf '%h\n' | xargs -n1 dirname | xargs -n1 dirname | xargs -n1 basename | sort -u); do
    for p in hover nearest; do
      [ -s "$out/base_${sc}_$p.json" ] || OMP_NUM_THREADS=1 pfdrl evaluate --policy $p --scenario "$sc" --episodes 16 \
        --seed 1000000 --record summary --out "$(mktemp -d)/eval" --json > "$out/base_${sc}_$p.json"
    done
  done
done
find "$@" -name results.json -printf '%h\n' | sort | xargs -P 2 -I{} bash -c 'ev {}'
