#!/usr/bin/env bash
# AutoMBPO on Slurm: zenohd and the learner on the first node, env servers and
# workers on the others. Size it with the variables below (or sbatch --export).
#SBATCH --job-name=autombpo
#SBATCH --nodes=3
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=48:00:00
#SBATCH --output=autombpo-%j.log
set -euo pipefail

AUTOMBPO_HOME="${AUTOMBPO_HOME:-$SLURM_SUBMIT_DIR}"      # a built checkout (make setup)
PRESET="${PRESET:-paper-hopper}"
RUN="${RUN:-autombpo-$SLURM_JOB_ID}"
RUN_DIR="${RUN_DIR:-$AUTOMBPO_HOME/runs/$RUN}"
PORT="${PORT:-7447}"
SLOTS_PER_NODE="${SLOTS_PER_NODE:-4}"                    # MBPO instances per worker node
ENV_SERVERS_PER_NODE="${ENV_SERVERS_PER_NODE:-2}"
THREADS_PER_NODE="${THREADS_PER_NODE:-$SLURM_CPUS_PER_TASK}"

BIN="$AUTOMBPO_HOME/target/release"
[ -x "$BIN/autombpo-learner" ] || BIN="$AUTOMBPO_HOME/target/debug"
VENV="$AUTOMBPO_HOME/.venv"
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head="${nodes[0]}"
endpoint="tcp/$head:$PORT"
mkdir -p "$RUN_DIR/logs"

# The learner is the router: one process on the head node, no separate zenohd.
srun --nodes=1 --ntasks=1 -w "$head" "$BIN/autombpo-learner" train --preset "$PRESET" --run "$RUN" \
    --run-dir "$RUN_DIR" --zenoh-mode router --listen "tcp/0.0.0.0:$PORT" >"$RUN_DIR/logs/learner.log" 2>&1 &
learner=$!
sleep 10

for node in "${nodes[@]:1}"; do
    for i in $(seq 1 "$ENV_SERVERS_PER_NODE"); do
        srun --nodes=1 --ntasks=1 --overlap -w "$node" "$VENV/bin/autombpo-env-server" --mode client \
            --connect "$endpoint" --id "env-$node-$i" >"$RUN_DIR/logs/env-$node-$i.log" 2>&1 &
    done
    srun --nodes=1 --ntasks=1 --overlap -w "$node" "$BIN/autombpo-worker" --run "$RUN" --id "worker-$node" \
        --zenoh-mode client --connect "$endpoint" --slots "$SLOTS_PER_NODE" --threads "$THREADS_PER_NODE" \
        >"$RUN_DIR/logs/worker-$node.log" 2>&1 &
done

# The run ends when the learner does; a resubmitted job resumes it (train --resume "$RUN_DIR").
wait "$learner"
