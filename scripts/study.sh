#!/usr/bin/env bash
# The personalisation study (docs/results.md, "When does personalisation help?") as a user runs
# it: one `pfdrl compare` per part, each into its own --out under STUDY_DIR (outside the work
# tree). Every part resumes where it stopped when run again (compare skips finished cells and
# resumes the others from their checkpoints), so the study can run in pieces on a machine that
# stops jobs: `scripts/study.sh STUDY_DIR [PART...]`, then `scripts/study.sh STUDY_DIR report`.
#
# Parts (the default learner and budget, greedy curves on the 16 standard worlds):
#   headline  moving-45, the five algorithms, 10 seeds
#   coverage  coverage-45, the five algorithms, 5 seeds
#   wide      wide-45, the five algorithms, 5 seeds
#   hetero    moving-45 at heterogeneity 0, 0.35 and 1 (0.7 is the headline), MADDPG / F- / PF-, 5 seeds
#   comm      moving-45, F-MADDPG and PF-MADDPG aggregating every 4, 16 and 64 rounds, 5 seeds
#   report    the report of every finished cell: compare --from every part into STUDY_DIR/report
# JOBS (default: the CPU cores) and BACKEND (local | ray; RAY_ADDRESS to join a cluster) pass through.
set -euo pipefail
dir=${1:?usage: scripts/study.sh STUDY_DIR [headline|coverage|wide|hetero|comm|report]...}
shift
parts=("$@")
[ ${#parts[@]} -gt 0 ] || parts=(headline coverage wide hetero comm report)
five=maddpg,f-maddpg,pf-maddpg,apf-maddpg,fedprox-maddpg
common=(--record summary --no-figures --backend "${BACKEND:-local}")
[ -n "${JOBS:-}" ] && common+=(--jobs "$JOBS")
mkdir -p "$dir"
run() { # part, compare args...
  local part=$1; shift
  local start; start=$(date +%s)
  pfdrl compare "$@" "${common[@]}" --out "$dir/$part" --json > "$dir/$part.json" 2> "$dir/$part.err" \
    && status=0 || status=$?
  echo "$(date -u +%FT%TZ) $part exit $status wall $(( $(date +%s) - start )) s" >> "$dir/times.txt"
  return 0  # exit 130 (stopped, resumable) or 1 (a failed cell, named in $part.err): the next part runs
}
for part in "${parts[@]}"; do
  case $part in
    headline) run headline --scenario moving-45 --algos "$five" --seeds 10 ;;
    coverage) run coverage --scenario coverage-45 --algos "$five" --seeds 5 ;;
    wide) run wide --scenario wide-45 --algos "$five" --seeds 5 ;;
    hetero) run hetero --scenario moving-45 --heterogeneity 0,0.35,1 --algos maddpg,f-maddpg,pf-maddpg --seeds 5 ;;
    comm) run comm --scenario moving-45 --algos f-maddpg,pf-maddpg --aggregate-every 4,16,64 --seeds 5 ;;
    report)
      from=()
      for p in headline coverage wide hetero comm; do [ -d "$dir/$p" ] && from+=(--from "$dir/$p"); done
      pfdrl compare "${from[@]}" --out "$dir/report" ;;
    *) echo "scripts/study.sh: unknown part '$part'" >&2; exit 2 ;;
  esac
done
