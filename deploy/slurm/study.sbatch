#!/usr/bin/env bash
# One unit of the study (scripts/study.sh, docs/study/PROTOCOL.md) per task of a Slurm job array:
# a training run (train-s1), a chunk of 8 seeds of an arm (mbpo/c0) or a PBT population (pbt/c0),
# with its learner, env server and worker on the task's node, over loopback. The units of one
# array are independent; deploy/slurm/study-submit.sh submits them in the order they depend on
# each other. Every task writes into the shared checkout (AUTOMBPO_HOME): its unit's results and
# kit under docs/study/protocol-1/ (as `make study` does) and its run dir under study-results/.
# A unit's returns are the same bits on any node and any number of slots (one libtorch thread a
# slot), so a study split over nodes gives what one machine gives.
#
# The learner listens on 127.0.0.1 without credentials, as `make study` does: the job asks for
# whole nodes (--exclusive), so no other user's process shares that loopback.
#
#   STUDY_UNITS   the array's units, space-separated (task i runs the i-th); set by study-submit.sh
#   STUDY_SLOTS   worker slots (default: the task's CPUs)
#   STUDY_CHECK   as in scripts/study.sh: the smoke-scale check into that dir, not the protocol
#SBATCH --job-name=autombpo-study
#SBATCH --nodes=1
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=8
#SBATCH --exclusive
#SBATCH --time=12:00:00
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --output=autombpo-study-%A_%a.log
set -euo pipefail

AUTOMBPO_HOME="${AUTOMBPO_HOME:-$SLURM_SUBMIT_DIR}"
read -ra units <<<"${STUDY_UNITS:?set STUDY_UNITS to the units of the array (deploy/slurm/study-submit.sh does)}"
unit="${units[${SLURM_ARRAY_TASK_ID:?submit it as an array: deploy/slurm/study-submit.sh}]:-}"
[ -n "$unit" ] || { echo "study[$SLURM_JOB_ID]: no unit $SLURM_ARRAY_TASK_ID in STUDY_UNITS" >&2; exit 1; }
case "$unit" in
    baseline) phase=baseline ;;
    grid-*) phase=grid ;;
    train-ror | ror/*) phase=ror ;;
    train-*) phase=train ;;
    long-*) phase=long ;;
    pbt/*) phase=pbt ;;
    p2/*) phase=p2 ;;
    *) phase=arms ;;
esac
echo "study[$SLURM_JOB_ID]: $unit ($phase) on $(hostname -s)"
# A port per job, so that two tasks on one node (without --exclusive) do not collide.
export STUDY_ONLY="$unit" STUDY_PHASES="$phase" STUDY_PORT="$(( 20000 + SLURM_JOB_ID % 40000 ))"
export STUDY_SLOTS="${STUDY_SLOTS:-${SLURM_CPUS_PER_TASK:-2}}"
exec "$AUTOMBPO_HOME/scripts/study.sh"
