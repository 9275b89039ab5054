#!/usr/bin/env bash
# One unit of the study's workflow (workflow/Snakefile) per task of a Slurm job array: snakemake
# run on the task's node for the unit's target file, its learner, env server and worker there
# over loopback. The units of one array are independent; deploy/slurm/study-submit.sh submits
# them in the waves they depend on. Every task writes into the shared checkout (AUTOMBPO_HOME):
# its unit's result and record land by rename, so tasks on several nodes never share a file.
#
# The learner listens on 127.0.0.1 without credentials, as `make study` does: the job asks for
# whole nodes (--exclusive), so no other user's process shares that loopback.
#
#   STUDY_UNITS    the array's units, "UNIT=TARGET ..." (task i runs the i-th); set by study-submit.sh
#   STUDY_ARGS     more snakemake options (--configfile, --directory); set by study-submit.sh
#   STUDY_CONFIG   snakemake's --config overrides (study=DIR out=DIR bin=DIR); set by study-submit.sh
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
entry="${units[${SLURM_ARRAY_TASK_ID:?submit it as an array: deploy/slurm/study-submit.sh}]:-}"
[ -n "$entry" ] || { echo "study[$SLURM_JOB_ID]: no unit $SLURM_ARRAY_TASK_ID in STUDY_UNITS" >&2; exit 1; }
echo "study[$SLURM_JOB_ID]: ${entry%%=*} on $(hostname -s)"
cd "$AUTOMBPO_HOME"
# shellcheck disable=SC2086
exec .venv/bin/snakemake -s workflow/Snakefile --cores "${SLURM_CPUS_PER_TASK:-2}" \
    ${STUDY_ARGS:-} --config slots="${SLURM_CPUS_PER_TASK:-2}" ${STUDY_CONFIG:-} -- "${entry#*=}"
