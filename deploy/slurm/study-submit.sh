#!/usr/bin/env bash
# Submits the study's units not yet done (scripts/study.sh's STUDY_LIST) as Slurm job arrays of
# deploy/slurm/study.sbatch, in three waves that wait for each other: the reward baseline; then
# what needs only it (the training runs, the fixed schedules' chunks, PBT); then the trained
# controllers' chunks. Run it from a built checkout on a filesystem every node sees; extra
# arguments go to every sbatch (e.g. --partition, --cpus-per-task). Run it again after a failure:
# only what is not done is submitted.
#
#   STUDY_PHASES   the phases whose units are submitted (default: grid baseline train arms ror long pbt p2)
#   STUDY_CHECK    the smoke-scale check of scripts/study.sh, into that dir
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/../.." && pwd)"
export AUTOMBPO_HOME="$ROOT"
phases="${STUDY_PHASES:-grid baseline train arms ror long pbt p2}"
mapfile -t units < <(STUDY_LIST=1 STUDY_PHASES="$phases" "$ROOT/scripts/study.sh")
first=() second=() third=()
for unit in "${units[@]}"; do
    case "$unit" in
        baseline) first+=("$unit") ;;
        grid-* | train-* | mbpo/* | best-fixed/* | long-mbpo/* | long-best-fixed/* | pbt/* | p2/mbpo/* | p2/best-fixed/*)
            second+=("$unit") ;;
        *) third+=("$unit") ;;
    esac
done
after=()
for wave in first second third; do
    declare -n list="$wave"
    if [ "${#list[@]}" -gt 0 ]; then
        job="$(STUDY_UNITS="${list[*]}" sbatch --parsable --export=ALL --array="0-$(( ${#list[@]} - 1 ))" \
            "${after[@]}" "$@" "$ROOT/deploy/slurm/study.sbatch")"
        job="${job%%;*}"
        echo "study-submit: job $job: ${list[*]}"
        after=(--dependency="afterok:$job")
    fi
    unset -n list
done
[ "${#units[@]}" -gt 0 ] || echo "study-submit: nothing left to run"
