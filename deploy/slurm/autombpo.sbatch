#!/usr/bin/env bash
# AutoMBPO on Slurm: the learner, which is also the Zenoh router (QUIC with TLS, user/password, the ACL of
# deploy/zenohd/router.json5), on the first node; env servers and workers on the others (on a
# one-node allocation, beside the learner). Size it with the variables below (or
# sbatch --export). The same script starts a new run (the plain-MBPO baseline, then training),
# resumes an interrupted one when resubmitted with the same RUN_DIR, and ends at once on a
# finished one: `autombpo-learner launch` decides from the run dir.
#
# Secrets: SECRETS (default /etc/autombpo) holds tls/ca.crt, tls/router.{crt,key} and
# credentials.txt on a filesystem every node sees (deploy/zenohd/make-test-certs.sh makes a
# test set; the router certificate must name the first node). The job writes each role's Zenoh
# config into RUN_DIR/zenoh (owner-only) from them with deploy/zenohd/make-configs.sh.
#SBATCH --job-name=autombpo
#SBATCH --nodes=3
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --time=48:00:00
#SBATCH --output=autombpo-%j.log
set -euo pipefail

AUTOMBPO_HOME="${AUTOMBPO_HOME:-$SLURM_SUBMIT_DIR}"      # a built checkout (make setup)
PRESET="${PRESET:-paper-hopper}"
RUN="${RUN:-autombpo}"
RUN_DIR="${RUN_DIR:-$AUTOMBPO_HOME/runs/$RUN}"          # keep it to resume: resubmit with the same RUN_DIR
SECRETS="${SECRETS:-/etc/autombpo}"
PORT="${PORT:-7447}"
SLOTS_PER_NODE="${SLOTS_PER_NODE:-4}"                    # MBPO instances per worker node
ENV_SERVERS_PER_NODE="${ENV_SERVERS_PER_NODE:-2}"
THREADS_PER_NODE="${THREADS_PER_NODE:-$SLURM_CPUS_PER_TASK}"
LEARNER_ARGS="${LEARNER_ARGS:-}"                         # more `launch` flags, e.g. "--set learner.total_episodes=40"

BIN="${AUTOMBPO_BIN:-$AUTOMBPO_HOME/target/release}"     # the binaries (default: release, else debug)
[ -x "$BIN/autombpo-learner" ] || BIN="$AUTOMBPO_HOME/target/debug"
VENV="$AUTOMBPO_HOME/.venv"
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head="${nodes[0]}"
workers=("${nodes[@]:1}")
[ "${#workers[@]}" -gt 0 ] || workers=("$head")
umask 077
mkdir -p "$RUN_DIR/logs"

# Each role's config, passwords included, from the shared secrets: written where only this user
# reads them (the script's umask), for this job's head node.
zenoh="$RUN_DIR/zenoh"
"$AUTOMBPO_HOME/deploy/zenohd/make-configs.sh" "$SECRETS" "quic/$head:$PORT" "$zenoh" >/dev/null

# The learner is the router. `launch` runs the baseline unless RUN_DIR/baseline.json exists, then
# trains, resuming either from its state.json; on a finished run it exits at once.
# shellcheck disable=SC2086
srun --nodes=1 --ntasks=1 --overlap -w "$head" "$BIN/autombpo-learner" launch --preset "$PRESET" --run "$RUN" \
    --run-dir "$RUN_DIR" --zenoh-config "$zenoh/router.json5" $LEARNER_ARGS \
    >>"$RUN_DIR/logs/learner.log" 2>&1 &
learner=$!
# Until the learner is up (its liveliness token, seen with the read-only monitor role), or has
# exited (a finished run, a refused config).
until "$BIN/autombpo-monitor" --run "$RUN" --probe learner/learner --zenoh-config "$zenoh/monitor.json5" >/dev/null 2>&1; do
    if ! kill -0 "$learner" 2>/dev/null; then
        wait "$learner" && status=0 || status=$?
        echo "autombpo: the learner exited ($status) before it was up; see $RUN_DIR/logs/learner.log"
        exit "$status"
    fi
    sleep 1
done

# Each env server also serves on a unix socket of its node (owner-only: the umask above), and the
# worker beside it links to those directly (--local-env): its env steps never cross the router.
for node in "${workers[@]}"; do
    local_envs=()
    for i in $(seq 1 "$ENV_SERVERS_PER_NODE"); do
        socket="unixsock-stream//tmp/autombpo-$SLURM_JOB_ID-$node-$i.sock"
        local_envs+=(--local-env "$socket")
        srun --nodes=1 --ntasks=1 --overlap -w "$node" "$VENV/bin/autombpo-env-server" \
            --config "$zenoh/envserver.json5" --local-listen "$socket" --id "env-$node-$i" \
            >>"$RUN_DIR/logs/env-$node-$i.log" 2>&1 &
    done
    srun --nodes=1 --ntasks=1 --overlap -w "$node" "$BIN/autombpo-worker" --run "$RUN" --id "worker-$node" \
        --zenoh-config "$zenoh/worker.json5" "${local_envs[@]}" --slots "$SLOTS_PER_NODE" \
        --threads "$THREADS_PER_NODE" >>"$RUN_DIR/logs/worker-$node.log" 2>&1 &
done

# The job ends with the learner (Slurm then stops the env servers and workers) and with its
# exit status.
wait "$learner"
