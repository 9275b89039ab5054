#!/usr/bin/env bash
# More workers for a running AutoMBPO job (autombpo.sbatch): env servers and a worker on each node
# of this job, joined to the run in RUN_DIR, from what that job publishes there: RUN_DIR/zenoh/join
# (the run's name, its router's endpoint, the job) and the role bundles beside it (the CA
# certificate, the worker's and env server's logins). Replaces the capacity of a lost node, or
# adds some while a run is going:
#
#   sbatch --nodes=1 --export=ALL,RUN_DIR=/shared/runs/hopper deploy/slurm/worker.sbatch
#
# It waits (up to JOIN_TIMEOUT) for the run's learner to be up, and ends when its workers do: a
# worker exits 0 once the run is over (drained; the learner says so), or when the run's job
# stops its router for good. It joins the router the run published at its start: if the run's
# job is requeued onto another head node, submit it again.
#SBATCH --job-name=autombpo-workers
#SBATCH --nodes=1
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --mem=18G
#SBATCH --time=48:00:00
#SBATCH --no-kill
#SBATCH --open-mode=append
#SBATCH --output=autombpo-workers-%j.log
set -euo pipefail

AUTOMBPO_HOME="${AUTOMBPO_HOME:-$SLURM_SUBMIT_DIR}"
RUN_DIR="${RUN_DIR:?RUN_DIR: the run dir of the running job to join}"
CPUS_PER_NODE="${CPUS_PER_NODE:-${SLURM_CPUS_PER_TASK:-$SLURM_CPUS_ON_NODE}}"
THREADS_PER_SLOT="${THREADS_PER_SLOT:-2}"
SLOTS_PER_NODE="${SLOTS_PER_NODE:-$(( CPUS_PER_NODE / THREADS_PER_SLOT > 0 ? CPUS_PER_NODE / THREADS_PER_SLOT : 1 ))}"
SLOTS_PER_ENV_SERVER="${SLOTS_PER_ENV_SERVER:-8}"
ENV_SERVERS_PER_NODE="${ENV_SERVERS_PER_NODE:-$(( (SLOTS_PER_NODE + SLOTS_PER_ENV_SERVER - 1) / SLOTS_PER_ENV_SERVER ))}"
JOIN_TIMEOUT="${JOIN_TIMEOUT:-600}"                      # seconds until the run's learner must be up
SOCKET_DIR="${SOCKET_DIR:-/tmp/autombpo-$(id -un)-$SLURM_JOB_ID}"
BIN="${AUTOMBPO_BIN:-$AUTOMBPO_HOME/target/release}"
[ -x "$BIN/autombpo-worker" ] || BIN="$AUTOMBPO_HOME/target/debug"
VENV="$AUTOMBPO_HOME/.venv"
zenoh="$RUN_DIR/zenoh"
published="$zenoh/join"
say() { echo "autombpo-workers[$SLURM_JOB_ID]: $*"; }
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
umask 077
# shellcheck source=deploy/slurm/memory.sh
source "$AUTOMBPO_HOME/deploy/slurm/memory.sh"
check_memory "$(worker_node_mib)"

# field NAME: a line NAME=VALUE of the published file (read, never sourced: it is data).
field() { sed -n "s/^$1=//p" "$published" | head -n 1; }
deadline=$(( $(date +%s) + JOIN_TIMEOUT ))
until [ -r "$published" ] && "$BIN/autombpo-monitor" --run "$(field run)" --probe learner/learner \
    --zenoh-config "$zenoh/monitor/monitor.json5" >/dev/null 2>&1; do
    [ "$(date +%s)" -lt "$deadline" ] || { say "no running learner published in $published within ${JOIN_TIMEOUT}s: is the run's job running?"; exit 1; }
    sleep 2
done
run="$(field run)"
# A run with its own worker login (worker@RUN, deploy/README.md) is joined with that one.
worker_bundle="$zenoh/worker@$run"
[ -d "$worker_bundle" ] || worker_bundle="$zenoh/worker"
say "joining run $run at $(field endpoint) (job $(field job)) with ${nodes[*]}: $SLOTS_PER_NODE slots and $ENV_SERVERS_PER_NODE env servers per node"

srun --nodes="$SLURM_NNODES" --ntasks="$SLURM_NNODES" --ntasks-per-node=1 -c 1 --overlap --kill-on-bad-exit=1 \
    "$AUTOMBPO_HOME/deploy/slurm/node-check.sh" "$SOCKET_DIR" "$zenoh/envserver/envserver.json5" \
    "$worker_bundle/worker.json5" "$BIN/autombpo-worker" "$VENV/bin/autombpo-env-server" "$RUN_DIR/logs" \
    || { say "a node failed its check (above); nothing was started"; exit 1; }

# As autombpo.sbatch starts its workers' nodes: env servers on unix sockets beside the worker.
steps=()
for node in "${nodes[@]}"; do
    local_envs=()
    for i in $(seq 1 "$ENV_SERVERS_PER_NODE"); do
        socket="unixsock-stream/$SOCKET_DIR/$node-env$i.sock"
        local_envs+=(--local-env "$socket")
        srun --nodes=1 --ntasks=1 -c 1 --overlap -w "$node" "$AUTOMBPO_HOME/deploy/slurm/respawn.sh" \
            "$VENV/bin/autombpo-env-server" --config "$zenoh/envserver/envserver.json5" --local-listen "$socket" \
            --id "env-$SLURM_JOB_ID-$node-$i" >>"$RUN_DIR/logs/env-$SLURM_JOB_ID-$node-$i.log" 2>&1 &
    done
    srun --nodes=1 --ntasks=1 -c "$CPUS_PER_NODE" --overlap -w "$node" "$AUTOMBPO_HOME/deploy/slurm/respawn.sh" \
        "$BIN/autombpo-worker" --run "$run" --id "worker-$SLURM_JOB_ID-$node" --zenoh-config "$worker_bundle/worker.json5" \
        "${local_envs[@]}" --slots "$SLOTS_PER_NODE" --threads "$(( SLOTS_PER_NODE * THREADS_PER_SLOT ))" \
        >>"$RUN_DIR/logs/worker-$SLURM_JOB_ID-$node.log" 2>&1 &
    steps+=($!)
done

# The job ends once every worker has (Slurm then stops the env servers), with the worst status.
status=0
for step in "${steps[@]}"; do
    while :; do
        wait "$step" && s=0 || s=$?
        kill -0 "$step" 2>/dev/null || break
    done
    [ "$s" -le "$status" ] || status=$s
done
say "the workers exited ($status)"
exit "$status"
