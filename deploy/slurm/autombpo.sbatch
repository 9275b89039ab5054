#!/usr/bin/env bash
# AutoMBPO on Slurm: the learner, which is also the Zenoh router (QUIC with TLS, user/password, the
# ACL of deploy/zenohd/router.json5), on the first node of the allocation; env servers and workers
# on the others (on a one-node allocation, beside the learner). Size it with the variables below
# (or sbatch --export); deploy/README.md, "Slurm", works an 8 x 32-core example. The same script
# starts a new run (the plain-MBPO baseline, then training), resumes an interrupted one when
# resubmitted or requeued with the same RUN_DIR, and ends at once on a finished one: `launch`
# decides from the run dir.
#
# Secrets: SECRETS holds tls/ca.crt, tls/router.{crt,key} and credentials.txt on a filesystem
# every node sees, readable by the job's user. Slurm picks the head node only when the job starts
# (and may pick another after a requeue), so the router certificate must name every node that can
# become head: a subjectAltName per node or a wildcard (make-test-certs.sh takes them all). The
# job checks both on every node before it starts anything, and writes each role's bundle into
# RUN_DIR/zenoh (owner-only) with deploy/zenohd/make-bundles.sh. Every process of the job runs as
# the job's user, who reads every bundle: the roles' ACL still holds, their passwords are not
# kept from each other (deploy/README.md, "Slurm").
#
# Faults: a lost worker node leaves the job running (--no-kill); the learner hands its episodes
# to the other slots. Env servers and workers that exit with an error are restarted, and a
# learner that crashes (killed, a panic) comes back on the same node and port and resumes from
# RUN_DIR (deploy/slurm/respawn.sh). Near the time limit Slurm sends USR1 (--signal): the learner
# drains (hands out no more episodes; those in flight finish, within the time left less
# DRAIN_MARGIN), then the job requeues itself (--requeue) and the next start resumes from RUN_DIR.
# More workers join a running job's run from what it publishes in RUN_DIR/zenoh
# (deploy/slurm/worker.sbatch).
#SBATCH --job-name=autombpo
#SBATCH --nodes=3
#SBATCH --ntasks-per-node=1
#SBATCH --cpus-per-task=16
#SBATCH --mem=18G
#SBATCH --time=48:00:00
#SBATCH --no-kill
#SBATCH --requeue
#SBATCH --signal=B:USR1@600
#SBATCH --open-mode=append
#SBATCH --output=autombpo-%j.log
set -euo pipefail

AUTOMBPO_HOME="${AUTOMBPO_HOME:-$SLURM_SUBMIT_DIR}"      # a built checkout (make setup), on every node
PRESET="${PRESET:-paper-hopper}"
RUN="${RUN:-autombpo}"
RUN_DIR="${RUN_DIR:-$AUTOMBPO_HOME/runs/$RUN}"          # keep it to resume: resubmit with the same RUN_DIR
SECRETS="${SECRETS:-$AUTOMBPO_HOME/secrets}"             # shared, like the checkout (git ignores it)
# The router's UDP port: one per job (from the job id) unless set, so that jobs whose heads share
# a node do not collide; a port found taken when the learner binds it is replaced by another.
PORT="${PORT:-}"
CPUS_PER_NODE="${CPUS_PER_NODE:-${SLURM_CPUS_PER_TASK:-$SLURM_CPUS_ON_NODE}}"
THREADS_PER_SLOT="${THREADS_PER_SLOT:-2}"                # libtorch threads per MBPO instance
SLOTS_PER_NODE="${SLOTS_PER_NODE:-$(( CPUS_PER_NODE / THREADS_PER_SLOT > 0 ? CPUS_PER_NODE / THREADS_PER_SLOT : 1 ))}"
SLOTS_PER_ENV_SERVER="${SLOTS_PER_ENV_SERVER:-8}"
# Worker processes per node, the node's slots split evenly between them: one process holds every
# slot by default; more isolate the slots' failures (a crash takes its process's slots only).
WORKERS_PER_NODE="${WORKERS_PER_NODE:-1}"
ENV_SERVERS_PER_NODE="${ENV_SERVERS_PER_NODE:-$(( (SLOTS_PER_NODE + SLOTS_PER_ENV_SERVER - 1) / SLOTS_PER_ENV_SERVER ))}"
LEARNER_CPUS="${LEARNER_CPUS:-$(( CPUS_PER_NODE < 2 ? CPUS_PER_NODE : 2 ))}"
PROBE_TIMEOUT="${PROBE_TIMEOUT:-300}"                     # seconds until the learner must be up
SOCKET_DIR="${SOCKET_DIR:-/tmp/autombpo-$(id -un)-$SLURM_JOB_ID}"   # node-local, owner-only
LEARNER_ARGS="${LEARNER_ARGS:-}"                         # more `launch` flags, e.g. "--set learner.total_episodes=40"
DRAIN_MARGIN="${DRAIN_MARGIN:-60}"                       # seconds of the time limit kept for the requeue itself

BIN="${AUTOMBPO_BIN:-$AUTOMBPO_HOME/target/release}"     # the binaries (default: release, else debug)
[ -x "$BIN/autombpo-learner" ] || BIN="$AUTOMBPO_HOME/target/debug"
VENV="$AUTOMBPO_HOME/.venv"
mapfile -t nodes < <(scontrol show hostnames "$SLURM_JOB_NODELIST")
head="${nodes[0]}"
workers=("${nodes[@]:1}")
[ "${#workers[@]}" -gt 0 ] || workers=("$head")
umask 077
mkdir -p "$RUN_DIR/logs"
say() { echo "autombpo[$SLURM_JOB_ID.${SLURM_RESTART_COUNT:-0}]: $*"; }
if ! [[ "$WORKERS_PER_NODE" =~ ^[1-9][0-9]*$ ]] || (( SLOTS_PER_NODE % WORKERS_PER_NODE != 0 )); then
    say "WORKERS_PER_NODE=$WORKERS_PER_NODE must be a whole number that divides SLOTS_PER_NODE=$SLOTS_PER_NODE"
    exit 1
fi
slots_per_worker=$(( SLOTS_PER_NODE / WORKERS_PER_NODE ))
# shellcheck source=deploy/slurm/memory.sh
source "$AUTOMBPO_HOME/deploy/slurm/memory.sh"
# A one-node job's head is also its worker node.
need=$(worker_node_mib)
[ "${#nodes[@]}" -gt 1 ] && (( MEM_LEARNER_MIB > need )) && need=$MEM_LEARNER_MIB
[ "${#nodes[@]}" -gt 1 ] || need=$(( need + MEM_LEARNER_MIB ))
check_memory "$need"
say "head $head, workers ${workers[*]}: $SLOTS_PER_NODE slots x $THREADS_PER_SLOT threads in $WORKERS_PER_NODE worker processes and $ENV_SERVERS_PER_NODE env servers per node"

# Near the time limit (--signal): drain, then requeue (the main loop below). The learner sees the
# drain file, hands out no more episodes and exits once those in flight are in; Slurm then stops
# every step and starts this script again, which resumes from RUN_DIR. The drain waits until the
# time left is DRAIN_MARGIN, then requeues with what is still in flight (it runs again).
draining=0
drain_deadline=0
# Seconds left before the time limit, from squeue's [D-]H:M:S (or M:S); 0 when unknown.
time_left() {
    local left days=0 h=0 m=0 sec=0
    left="$(squeue -h -j "$SLURM_JOB_ID" -o %L 2>/dev/null || true)"
    [[ "$left" == *-* ]] && { days="${left%%-*}"; left="${left#*-}"; }
    IFS=: read -ra parts <<<"$left"
    case "${#parts[@]}" in
        3) h="${parts[0]}" m="${parts[1]}" sec="${parts[2]}" ;;
        2) m="${parts[0]}" sec="${parts[1]}" ;;
        *) echo 0; return ;;
    esac
    [[ "$days$h$m$sec" =~ ^[0-9]+$ ]] || { echo 0; return; }
    echo $(( ((10#$days * 24 + 10#$h) * 60 + 10#$m) * 60 + 10#$sec ))
}
drain() {
    [ "$draining" = 0 ] || return 0
    draining=1
    drain_deadline=$(( $(date +%s) + $(time_left) - DRAIN_MARGIN ))
    touch "$RUN_DIR/drain"
    say "the time limit is near: draining (no more episodes handed out; those in flight finish by $(date -u -d "@$drain_deadline" +%H:%M:%S) UTC), then requeueing"
}
trap drain USR1

# One job per run dir: two learners resuming the same dir would both write it. A requeued job
# keeps its id and passes.
owner="$RUN_DIR/slurm-job"
if [ -f "$owner" ] && [ "$(cat "$owner")" != "$SLURM_JOB_ID" ] \
    && squeue -h -j "$(cat "$owner")" -o %T 2>/dev/null | grep -qvE '^(COMPLETED|CANCELLED|FAILED|TIMEOUT|NODE_FAIL|PREEMPTED|OUT_OF_MEMORY|BOOT_FAIL|DEADLINE)$'; then
    say "job $(cat "$owner") is running on $RUN_DIR; give this job another RUN_DIR"
    exit 1
fi
echo "$SLURM_JOB_ID" >"$owner"
# The drain asked of this job's last start is over: this start trains.
rm -f "$RUN_DIR/drain"

# Before anything starts: the secrets, on this node and then on every node (a node-local or
# root-owned secrets dir fails here, not as workers that never join).
for file in tls/ca.crt tls/router.crt tls/router.key credentials.txt; do
    [ -r "$SECRETS/$file" ] || { say "cannot read $SECRETS/$file as $(id -un) on $(hostname -s): SECRETS must be a dir every node reads"; exit 1; }
done
if ! openssl x509 -in "$SECRETS/tls/router.crt" -noout -checkhost "$head" | grep -q 'does match'; then
    say "the router certificate $SECRETS/tls/router.crt does not name the head node $head: it must name every node that can become head ($(openssl x509 -in "$SECRETS/tls/router.crt" -noout -ext subjectAltName 2>&1 | tail -n +2 | tr -d ' '))"
    exit 1
fi
zenoh="$RUN_DIR/zenoh"
# All nodes at once: the shared files are readable there, and each gets a fresh private socket dir.
srun --nodes="$SLURM_NNODES" --ntasks="$SLURM_NNODES" --ntasks-per-node=1 -c 1 --overlap --kill-on-bad-exit=1 \
    "$AUTOMBPO_HOME/deploy/slurm/node-check.sh" "$SOCKET_DIR" "$SECRETS/tls/ca.crt" "$BIN/autombpo-worker" \
    "$VENV/bin/autombpo-env-server" "$RUN_DIR/logs" \
    || { say "a node failed its check (above); nothing was started"; exit 1; }

# The slots this allocation has against those a stage of the run keeps busy.
read -ra extra <<<"$LEARNER_ARGS"
config_args=()
for ((i = 0; i < ${#extra[@]}; i++)); do
    case "${extra[i]}" in
        --set | --config) config_args+=("${extra[i]}" "${extra[i + 1]:-}"); i=$((i + 1)) ;;
        --set=* | --config=*) config_args+=("${extra[i]}") ;;
    esac
done
busy="$("$BIN/autombpo-learner" config --preset "$PRESET" "${config_args[@]}" \
    | awk '/^\[/ {section = $0} section == "[learner]" && $1 == "episodes_per_stage" {print $3}')"
slots=$(( ${#workers[@]} * SLOTS_PER_NODE ))
if [ -n "$busy" ] && [ "$slots" -gt "$busy" ]; then
    say "warning: $slots worker slots, but a stage of this run keeps $busy busy (learner.episodes_per_stage): $(( slots - busy )) idle. Fill them with more runs behind this router (learner --run), a PBT population (pbt --population $slots) or a study's arms, or ask for fewer nodes"
fi

# The learner is the router. `launch` runs the baseline unless RUN_DIR/baseline.json exists, then
# trains, resuming either from its state.json; on a finished run it exits at once.
start_learner() {
    "$AUTOMBPO_HOME/deploy/zenohd/make-bundles.sh" "$SECRETS" "quic/$head:$PORT" "$zenoh" >/dev/null
    # shellcheck disable=SC2086
    srun --nodes=1 --ntasks=1 -c "$LEARNER_CPUS" --overlap -w "$head" "$AUTOMBPO_HOME/deploy/slurm/respawn.sh" --crashes-only \
        "$BIN/autombpo-learner" launch --preset "$PRESET" \
        --run "$RUN" --run-dir "$RUN_DIR" --zenoh-config "$zenoh/router/router.json5" $LEARNER_ARGS \
        >>"$RUN_DIR/logs/learner.log" 2>&1 &
    learner=$!
}
# Until the learner is up (its liveliness token, seen with the read-only monitor role) or the
# deadline; a learner that exits because its port is taken is started again on another port.
port_tries=1
[ -n "$PORT" ] || port_tries=5
for try in $(seq 0 $(( port_tries - 1 ))); do
    [ "$port_tries" = 1 ] || PORT=$(( 20000 + (SLURM_JOB_ID * 7 + try * 4099) % 40000 ))
    log_start=$(wc -c 2>/dev/null <"$RUN_DIR/logs/learner.log" || echo 0)
    start_learner
    deadline=$(( $(date +%s) + PROBE_TIMEOUT ))
    while ! why="$("$BIN/autombpo-monitor" --run "$RUN" --probe learner/learner --zenoh-config "$zenoh/router/monitor.json5" 2>&1)"; do
        if ! kill -0 "$learner" 2>/dev/null; then
            wait "$learner" && status=0 || status=$?
            if tail -c +"$(( log_start + 1 ))" "$RUN_DIR/logs/learner.log" | grep -qi 'address already in use'; then
                say "port $PORT is taken on $head; trying another"
                continue 2
            fi
            say "the learner exited ($status) before it was up; see $RUN_DIR/logs/learner.log"
            exit "$status"
        fi
        if [ "$(date +%s)" -ge "$deadline" ]; then
            say "the learner was not seen at quic/$head:$PORT within ${PROBE_TIMEOUT}s; the last probe said: $why"
            kill "$learner" 2>/dev/null || true
            exit 1
        fi
        sleep 2
    done
    break
done
kill -0 "$learner" 2>/dev/null || { say "no free port for the router on $head after $port_tries tries"; exit 1; }
say "the learner is up at quic/$head:$PORT (run $RUN in $RUN_DIR)"
# What a worker-only job needs to join this run (deploy/slurm/worker.sbatch), beside the bundles.
published="$zenoh/join"
printf 'run=%s\nendpoint=quic/%s:%s\njob=%s\n' "$RUN" "$head" "$PORT" "$SLURM_JOB_ID" >"$published.tmp"
mv "$published.tmp" "$published"

# Each env server also serves on a unix socket in the node's private socket dir, and the worker
# beside it links to those directly (--local-env): its env steps never cross the router.
for node in "${workers[@]}"; do
    local_envs=()
    for i in $(seq 1 "$ENV_SERVERS_PER_NODE"); do
        socket="unixsock-stream/$SOCKET_DIR/$node-env$i.sock"
        local_envs+=(--local-env "$socket")
        srun --nodes=1 --ntasks=1 -c 1 --overlap -w "$node" "$AUTOMBPO_HOME/deploy/slurm/respawn.sh" \
            "$VENV/bin/autombpo-env-server" --config "$zenoh/envserver/envserver.json5" --local-listen "$socket" \
            --id "env-$SLURM_JOB_ID-$node-$i" >>"$RUN_DIR/logs/env-$node-$i.log" 2>&1 &
    done
    for k in $(seq 1 "$WORKERS_PER_NODE"); do
        id="worker-$SLURM_JOB_ID-$node" log="$RUN_DIR/logs/worker-$node.log"
        [ "$WORKERS_PER_NODE" = 1 ] || { id="$id-$k"; log="$RUN_DIR/logs/worker-$node-$k.log"; }
        srun --nodes=1 --ntasks=1 -c "$CPUS_PER_NODE" --overlap -w "$node" "$AUTOMBPO_HOME/deploy/slurm/respawn.sh" \
            "$BIN/autombpo-worker" --run "$RUN" --id "$id" --zenoh-config "$zenoh/worker/worker.json5" \
            "${local_envs[@]}" --slots "$slots_per_worker" --threads "$(( slots_per_worker * THREADS_PER_SLOT ))" \
            >>"$log" 2>&1 &
    done
done

# The job ends with the learner (Slurm then stops the env servers and workers) and with its
# exit status; a trapped signal wakes `wait` early, so wait until the learner is really gone.
# Draining, the learner's exit (or the drain's deadline) requeues the job, unless the run
# finished meanwhile.
while :; do
    if [ "$draining" = 1 ] && kill -0 "$learner" 2>/dev/null && [ "$(date +%s)" -lt "$drain_deadline" ]; then
        sleep 1 &
        wait $! || true
        continue
    fi
    [ "$draining" = 0 ] || break
    wait "$learner" && status=0 || status=$?
    kill -0 "$learner" 2>/dev/null || break
done
rm -f "$published"
if [ "$draining" = 1 ] && ! grep -q '"finished": true' "$RUN_DIR/state.json" 2>/dev/null; then
    if kill -0 "$learner" 2>/dev/null; then
        say "the drain did not end by its deadline: requeueing with episodes in flight (they run again)"
    else
        say "drained: requeueing (the next start resumes from $RUN_DIR)"
    fi
    scontrol requeue "$SLURM_JOB_ID" || { say "scontrol requeue $SLURM_JOB_ID was refused"; exit 1; }
    # Slurm stops this script with the job's steps.
    while :; do sleep 5 & wait $! || true; done
fi
if [ "$draining" = 1 ]; then
    wait "$learner" && status=0 || status=$?
fi
say "the learner exited ($status)"
exit "$status"
