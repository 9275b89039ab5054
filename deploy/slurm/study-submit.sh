#!/usr/bin/env bash
# Submits the study's units not yet landed (autombpo_study.workflow) as Slurm job arrays of
# deploy/slurm/study.sbatch, in three waves that wait for each other: the reward baseline; then
# what needs only it (the training runs, the fixed schedules' chunks, PBT); then the trained
# controllers' chunks. Run it from a built checkout on a filesystem every node sees; extra
# arguments go to every sbatch (e.g. --partition, --cpus-per-task). Run it again after a
# failure: only what has not landed is submitted.
#
#   STUDY_CHECK=DIR   the smoke check (workflow/check.yaml) into DIR, its snakemake state there
#   STUDY_BIN         the binaries (default: the study config's, target/release)
#   STUDY_ONLY        only these units (space-separated patterns: baseline, protocol-1/train-s1,
#                     'protocol-1/mbpo/c*')
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
export AUTOMBPO_HOME="$ROOT"
args=() set=()
if [ -n "${STUDY_CHECK:-}" ]; then
    args+=(--configfile workflow/check.yaml --directory "$STUDY_CHECK")
    set+=("study=$STUDY_CHECK/study" "out=$STUDY_CHECK/study-results")
fi
[ -z "${STUDY_BIN:-}" ] || set+=("bin=$STUDY_BIN")
read -ra only <<<"${STUDY_ONLY:-*}"
listing="$(cd "$ROOT" && .venv/bin/python -m autombpo_study.workflow "${args[@]}" --config "${set[@]}")"
waves=("" "" "")
while read -r wave unit target; do
    [ -n "$unit" ] || continue
    for pattern in "${only[@]}"; do
        # shellcheck disable=SC2053
        if [[ "$unit" == $pattern ]]; then waves[$wave]+=" $unit=$target"; break; fi
    done
done <<<"$listing"
after=() submitted=0
for wave in 0 1 2; do
    read -ra list <<<"${waves[$wave]}"
    [ "${#list[@]}" -gt 0 ] || continue
    job="$(STUDY_UNITS="${list[*]}" STUDY_ARGS="${args[*]}" STUDY_CONFIG="${set[*]}" sbatch --parsable --export=ALL \
        --array="0-$(( ${#list[@]} - 1 ))" "${after[@]}" "$@" "$ROOT/deploy/slurm/study.sbatch")"
    job="${job%%;*}"
    echo "study-submit: job $job: ${list[*]%%=*}"
    after=(--dependency="afterok:$job")
    submitted=1
done
[ "$submitted" = 1 ] || echo "study-submit: nothing left to run"
