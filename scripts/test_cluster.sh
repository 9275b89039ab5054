#!/usr/bin/env bash
# make test-cluster: the Slurm recipe as a cluster runs it, on this machine. Installs Slurm and
# munge from Debian's packages where they are missing (root) and starts a cluster of
# TEST_CLUSTER_NODES (3) nodes: each node a network namespace with its own address and host name
# and its own slurmd, slurmctld in a namespace of its own beside them, all joined by a bridge in
# another; munge with a key of its own; task/affinity, so steps are bound to their CPUs. Jobs run
# as the unprivileged user amtest. Then it runs the tests of TEST_CLUSTER_TESTS, each submitting
# deploy/slurm/autombpo.sbatch unchanged with PRESET=smoke (only its variables and the
# allocation's size set):
#
#   smoke     learner on one node, env servers and workers on the others, to COMPLETED; every env
#             step on its worker's node (byte counters of every node's link); steps bound to
#             their CPUs; the warning about idle slots; a resubmission leaves the finished run alone
#   node_lost a worker node killed outright mid-training and set DOWN: the job goes on, the
#             node's episode is run on another, every episode exactly once
#   requeue   the time-limit path (--signal USR1) mid-stage: the learner drains (the episodes in
#             flight finish, no more are handed out), the job requeues itself and resumes from
#             the run dir; then the learner SIGKILLed mid-stage comes back and the run completes;
#             every episode exactly once, none finished run twice
#   join      a worker-only job (deploy/slurm/worker.sbatch) joins a running job's run and takes
#             an episode, then leaves when the run is over
#   two_jobs  two jobs at once, same run name, heads on the same node: neither sees the other
#   scancel   with every env server gone, scancel ends every process within KillWait; a
#             resubmission resumes and completes
#   study     the study's workflow (workflow/Snakefile) through Snakemake's Slurm executor at
#             smoke scale, its units behind one secure router and two on a node: a unit whose
#             learner is killed is retried and lands, one held past its time limit is killed
#             without stalling the rest and retried, and a second run finds nothing to do
#
# TEST_CLUSTER_NODES=1 TEST_CLUSTER_TESTS=smoke is the one-node case (everything beside the
# learner on amn1; 55 s here). The daemons, namespaces and /etc/hosts lines are removed on exit,
# and those of an earlier, killed run at the start; the user amtest stays.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export LIBTORCH_USE_PYTORCH=1 PATH="$ROOT/.venv/bin:$PATH"
WORK="$ROOT/target/test-cluster"
NODES="${TEST_CLUSTER_NODES:-3}"
TESTS="${TEST_CLUSTER_TESTS:-smoke node_lost requeue join two_jobs scancel scale study}"
TIMEOUT="${TEST_CLUSTER_TIMEOUT:-900}"   # per job
# The recipes' memory figures (deploy/slurm/memory.sh) for the smoke preset: what test_scale
# measured, rounded up.
SMOKE_MEM="MEM_PER_SLOT_MIB=64,MEM_PER_WORKER_MIB=256,MEM_PER_ENV_SERVER_MIB=160,MEM_LEARNER_MIB=256"
# TEST_CLUSTER_SET="key=value ...": config overrides (`--set`) for every job of the tests, e.g.
# "mbpo.init_exploration_steps=100" to make the work short (tests/README.md, issue 45).
P=amc                                    # namespaces amc-br, amc-ctl, amc-n1...; hosts amctl, amn1...
NET=10.231.7
USER_NAME=amtest
KILL_WAIT=30
MARK="# autombpo test-cluster"
fail() { echo "test-cluster: FAILED: $*" >&2; exit 1; }
say() { echo "test-cluster: $*"; }

if ! command -v sbatch >/dev/null || ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    [ "$(id -u)" = 0 ] || fail "Slurm is not installed and this is not root: apt-get install slurm-wlm munge"
    say "installing slurm-wlm and munge"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
fi
[ "$(id -u)" = 0 ] || fail "the cluster's namespaces and daemons need root"
[ "$NODES" -ge 1 ] || fail "TEST_CLUSTER_NODES must be at least 1"
for t in $TESTS; do
    [ "$t" = smoke ] || [ "$NODES" -ge 3 ] || fail "test $t needs TEST_CLUSTER_NODES >= 3"
done
cargo build --quiet --workspace --bins

node_names=()
for i in $(seq 1 "$NODES"); do node_names+=("amn$i"); done

# Everything of ours: the namespaces' processes (slurmd, slurmctld, the jobs' steps), munged,
# the namespaces, the host names; also what a killed earlier run left.
stop_cluster() {
    local ns pids
    for ns in $(ip netns list 2>/dev/null | awk -v p="$P-" 'index($1, p) == 1 {print $1}'); do
        pids="$(ip netns pids "$ns" 2>/dev/null || true)"
        [ -z "$pids" ] || kill -9 $pids 2>/dev/null || true
    done
    [ -f "$WORK/munge/munged.pid" ] && kill "$(cat "$WORK/munge/munged.pid")" 2>/dev/null || true
    for ns in $(ip netns list 2>/dev/null | awk -v p="$P-" 'index($1, p) == 1 {print $1}'); do
        ip netns del "$ns" 2>/dev/null || true
    done
    sed -i "/$MARK\$/d" /etc/hosts
}
stop_cluster
rm -rf "$WORK" /tmp/autombpo-"$USER_NAME"-*
trap stop_cluster EXIT
id "$USER_NAME" >/dev/null 2>&1 || useradd --system --no-create-home --shell /usr/sbin/nologin "$USER_NAME"
mkdir -p "$WORK"/{slurm/state,slurm/spool,munge,jobs,runs,home}
chown "$USER_NAME" "$WORK"/{jobs,runs,home}

# The network: a bridge in its own namespace, a veth from it into each node's namespace.
ip netns add "$P-br"
ip -n "$P-br" link add br0 type bridge
ip -n "$P-br" link set br0 up
add_host() { # add_host NAMESPACE HOSTNAME ADDRESS LINK
    ip netns add "$1"
    ip link add eth0 netns "$1" type veth peer name "$4" netns "$P-br"
    ip -n "$P-br" link set "$4" master br0 up
    ip -n "$1" addr add "$3/24" dev eth0
    ip -n "$1" link set eth0 up
    ip -n "$1" link set lo up
    echo "$3 $2 $MARK" >>/etc/hosts
}
add_host "$P-ctl" amctl "$NET.250" vctl
for i in $(seq 1 "$NODES"); do
    add_host "$P-n$i" "amn$i" "$NET.$((10 + i))" "v$i"
done

# munge: a key of our own and a socket under $WORK, shared by every node (one filesystem).
dd if=/dev/urandom of="$WORK/munge/munge.key" bs=1024 count=1 status=none
chown munge:munge "$WORK/munge" "$WORK/munge/munge.key"
chmod 711 "$WORK/munge"
chmod 400 "$WORK/munge/munge.key"
export MUNGE_SOCKET="$WORK/munge/munge.socket"
runuser -u munge -- munged --key-file="$WORK/munge/munge.key" --socket="$MUNGE_SOCKET" \
    --pid-file="$WORK/munge/munged.pid" --log-file="$WORK/munge/munged.log" --seed-file="$WORK/munge/munged.seed"

cpus="$(nproc)"
memory=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 / NODES - 512 ))
{
    cat <<CONF
ClusterName=amtest
SlurmctldHost=amctl($NET.250)
SlurmUser=root
AuthType=auth/munge
AuthInfo=socket=$MUNGE_SOCKET
CredType=cred/munge
StateSaveLocation=$WORK/slurm/state
SlurmdSpoolDir=$WORK/slurm/spool/%n
SlurmctldPidFile=$WORK/slurm/slurmctld.pid
SlurmdPidFile=$WORK/slurm/slurmd-%n.pid
SlurmctldLogFile=$WORK/slurm/slurmctld.log
SlurmdLogFile=$WORK/slurm/slurmd-%n.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/affinity
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$WORK/slurm/jobcomp.txt
SchedulerType=sched/builtin
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
# A job is requeueable only when it asks (the recipe's --requeue), as at many sites.
JobRequeue=0
ReturnToService=2
# A slurmd starved for a few seconds on a loaded 2-core machine is not a lost node.
SlurmdTimeout=30
KillWait=$KILL_WAIT
MinJobAge=3600
MpiDefault=none
CONF
    for i in $(seq 1 "$NODES"); do
        echo "NodeName=amn$i NodeAddr=$NET.$((10 + i)) CPUs=$cpus RealMemory=$memory State=UNKNOWN"
    done
    echo "PartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP"
} >"$WORK/slurm/slurm.conf"
# task/affinity loads the cgroup plugin: this machine's v1 hierarchy, left as it is.
printf 'CgroupPlugin=cgroup/v1\nCgroupMountpoint=/sys/fs/cgroup\n' >"$WORK/slurm/cgroup.conf"
export SLURM_CONF="$WORK/slurm/slurm.conf"

ctl() { ip netns exec "$P-ctl" "$@"; }
as_user() { ip netns exec "$P-ctl" runuser -u "$USER_NAME" -- "$@"; }
# The jobs' user must run the venv's Python. Where that lives in a home only root enters (pyenv
# under /root here), each node sees /root as a view that holds only the interpreter's tree, as a
# cluster shares its software with every node; the machine's own /root is left as it is.
python_real="$(readlink -f "$ROOT/.venv/bin/python3")"
node_view=""
if ! runuser -u "$USER_NAME" -- test -x "$python_real"; then
    case "$python_real" in
        /root/*)
            tree="${python_real#/root/}"
            tree="${tree%%/*}"
            mkdir -p "$WORK/rootview/$tree"
            chmod 755 "$WORK/rootview"
            node_view="mount --bind /root/$tree $WORK/rootview/$tree && mount --rbind $WORK/rootview /root && "
            ;;
        *) fail "$USER_NAME cannot run $python_real, the venv's Python: make it readable to every user" ;;
    esac
fi
# Each node also sees the cluster's config where srun looks for it without SLURM_CONF: the
# study's Slurm executor starts its job steps without the SLURM_ variables the allocation does
# not need (snakemake-executor-plugin-slurm-jobstep), SLURM_CONF among them.
start_slurmd() { ip netns exec "$P-n$1" unshare --uts --mount sh -c "${node_view}mount --bind $WORK/slurm /etc/slurm && hostname amn$1 && exec slurmd"; }
# The user's command on the controller's host with the nodes' view, for what runs the venv's
# Python there (a cluster's login node sees its shared software as the nodes do).
as_user_viewing() { ip netns exec "$P-ctl" unshare --mount sh -c "${node_view}exec runuser -u $USER_NAME -- \"\$@\"" - "$@"; }
ip netns exec "$P-ctl" unshare --uts sh -c "hostname amctl && exec slurmctld"
for i in $(seq 1 "$NODES"); do start_slurmd "$i"; done

# wait_for SECONDS WHAT CMD...: until CMD succeeds; fails naming WHAT after SECONDS.
wait_for() {
    local deadline=$(( $(date +%s) + $1 )) what="$2"
    shift 2
    until "$@"; do
        [ "$(date +%s)" -lt "$deadline" ] || fail "waited for $what"
        sleep 0.5
    done
}
all_idle() { [ "$(ctl sinfo -h -N -o '%T' 2>/dev/null | grep -c '^idle$')" = "$NODES" ]; }
wait_for 90 "all $NODES nodes idle in sinfo (see $WORK/slurm/*.log): $(ctl sinfo -N 2>&1 | tr '\n' ' ')" all_idle
say "$NODES-node Slurm up: ${node_names[*]} ($cpus CPUs each), task/affinity, jobs as $USER_NAME"

# A test CA, and a router certificate that names every node, since any can become a job's head,
# and the controller's host, where the study's router runs beside its snakemake.
secrets="$WORK/secrets"
deploy/zenohd/make-test-certs.sh "$secrets" "${node_names[@]}" amctl >/dev/null
chown -R "$USER_NAME" "$secrets"
chmod 700 "$secrets"

job_state() { ctl scontrol show job "$1" 2>/dev/null | grep -o 'JobState=[A-Z_]*' | cut -d= -f2; }
job_field() { ctl scontrol show job "$1" 2>/dev/null | grep -o "$2=[^ ]*" | cut -d= -f2; }
# wait_job ID SECONDS: until the job leaves PENDING/RUNNING/COMPLETING; prints its state.
wait_job() {
    local deadline=$(( $(date +%s) + $2 )) state
    while state="$(job_state "$1")"; [[ "$state" =~ ^(PENDING|CONFIGURING|RUNNING|COMPLETING|REQUEUED|RESIZING|SUSPENDED)$ ]]; do
        if [ "$(date +%s)" -ge "$deadline" ]; then
            ctl scancel "$1" || true
            echo "TIMEOUT"
            return
        fi
        sleep 1
    done
    echo "$state"
}
# submit RUN_DIR [SBATCH_OPTION...]: the shipped script, its variables (LEARNER_ARGS: more
# `launch` flags; TEST_CLUSTER_SET: config overrides for every job); the allocation's size from
# the options (default: every node, whole). Prints the job id.
submit() {
    local run_dir="$1" args="${LEARNER_ARGS:-}" kv
    shift
    for kv in ${TEST_CLUSTER_SET:-}; do args="$args --set $kv"; done
    [ "$#" -gt 0 ] || set -- --nodes="$NODES" --cpus-per-task="$cpus"
    mkdir -p "$run_dir"
    chown "$USER_NAME" "$run_dir"
    as_user sbatch --parsable --output="$WORK/jobs/job-%j.log" --mem="${MEM:-2G}" "$@" \
        --export="ALL,HOME=$WORK/home,AUTOMBPO_HOME=$ROOT,AUTOMBPO_BIN=$ROOT/target/debug,PRESET=smoke,RUN=cluster,RUN_DIR=$run_dir,SECRETS=$secrets,THREADS_PER_SLOT=1,SLOTS_PER_NODE=${SLOTS:-1},WORKERS_PER_NODE=${WORKERS:-1},ENV_SERVERS_PER_NODE=${ENV_SERVERS:-1},$SMOKE_MEM,LEARNER_ARGS=$args" \
        deploy/slurm/autombpo.sbatch
}
show_logs() { # show_logs JOB RUN_DIR
    for f in "$WORK/jobs/job-$1.log" "$2"/logs/*.log; do
        [ -f "$f" ] && { echo "== $f"; tail -n 20 "$f"; }
    done
    echo "== slurmctld"; tail -n 20 "$WORK/slurm/slurmctld.log"
    show_nodes
    return 0
}
# Each node's slurmd: alive or not, and its log's tail (a node that stops answering loses its
# share of a job; what its slurmd said last tells why).
show_nodes() {
    local node pid
    for node in "${node_names[@]}"; do
        pid="$(cat "$WORK/slurm/slurmd-$node.pid" 2>/dev/null || true)"
        if [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; then
            echo "== slurmd $node (pid $pid, alive)"
        else
            echo "== slurmd $node (pid ${pid:-none}, gone)"
        fi
        tail -n 12 "$WORK/slurm/slurmd-$node.log" 2>/dev/null || true
    done
    echo "== kernel (OOM kills, segfaults)"
    dmesg 2>/dev/null | grep -i -E "oom|killed process|segfault" | tail -n 5 || true
}
expect_completed() { # expect_completed JOB RUN_DIR [SECONDS]
    local state
    state="$(wait_job "$1" "${3:-$TIMEOUT}")"
    [ "$state" = COMPLETED ] || { show_logs "$1" "$2"; fail "job $1 is $state, not COMPLETED"; }
}
plain() { sed 's/\x1b\[[0-9;]*m//g' "$@"; }
# grep's exit status without -q: reading to the end, it never cuts the writer of a pipe short
# (with pipefail, a writer killed by SIGPIPE would fail a pipeline whose grep matched).
hasline() { grep "$@" >/dev/null; }
# check_run RUN_DIR [STAGES [EPISODES]]: a finished run of STAGES (2) stages of EPISODES (2)
# episodes, every episode exactly once.
check_run() {
    python3 - "$1" "${2:-2}" "${3:-2}" <<'PY' || fail "$1 is not a finished run with every episode exactly once"
import json, pathlib, sys
run, n, per = pathlib.Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3])
state = json.loads((run / "state.json").read_text())
assert state["finished"] and state["stage"] == n, f"state {state}"
stages = [json.loads(l) for l in (run / "stages.jsonl").read_text().splitlines()]
assert [s["stage"] for s in stages] == list(range(n)), f"stages {[s['stage'] for s in stages]}"
episodes = sorted(e for s in stages for e in s["episodes"])
assert episodes == list(range(per * n)), f"episodes {episodes}: each exactly once"
for f in ["checkpoints/best.ot", "checkpoints/current.ot", "baseline.json", "config.toml"]:
    assert (run / f).is_file(), f"{f} missing"
PY
}
# The reward baseline the fault tests' runs start from, so that they start training at once: the
# smoke run's, or, where the smoke test left none (it failed or did not run), one made for them
# by a job of its own. Prints the run dir that holds it.
baseline_source() {
    local own="$WORK/runs/baseline" dir job
    for dir in "$WORK/runs/smoke" "$own"; do
        [ -f "$dir/baseline.json" ] && { echo "$dir"; return; }
    done
    job="$(submit "$own")"
    say "making the later tests' reward baseline in job $job: the smoke test left none" >&2
    expect_completed "$job" "$own" >&2
    [ -f "$own/baseline.json" ] || fail "job $job left no baseline.json in $own"
    echo "$own"
}
with_baseline() {
    local src
    src="$(baseline_source)"
    rm -rf "$1"
    mkdir -p "$1"
    cp -a "$src/baseline.json" "$src/baseline" "$1/"
    chown -R "$USER_NAME" "$1"
}
# Bytes through node i's link into the bridge.
link_bytes() {
    ip -n "$P-br" -s -j link show "v$1" | python3 -c 'import json,sys; s=json.load(sys.stdin)[0]["stats64"]; print(s["rx"]["bytes"] + s["tx"]["bytes"])'
}
# router_stopped_check RUN_DIR SOCKET_DIR: the smoke job's router-stopped check (test_smoke).
# Prints what it saw; fails if the local step count did not grow with the router stopped, or if
# any env server counted a step on its network session.
router_stopped_check() {
    python3 - "$1" "$2" "$USER_NAME" <<'PY'
import glob, os, re, signal, subprocess, sys, time
import zenoh
from autombpo_env_server.server import zenoh_config
from autombpo_env_server.status import query_status

run_dir, socket_dir, user = sys.argv[1:]
deadline = time.monotonic() + 300 * float(os.environ.get("AUTOMBPO_TEST_SLOWDOWN", "1"))
ansi = re.compile(r"\x1b\[[0-9;]*m")
def pids(name):
    out = subprocess.run(["pgrep", "-u", user, "-x", name], capture_output=True, text=True).stdout
    return [int(p) for p in out.split()]
def env_made():
    for log in glob.glob(f"{run_dir}/logs/worker-*.log"):
        with open(log, errors="replace") as f:
            # Any make: one through the router must fail the counts below, not time out here.
            if any("env made" in ansi.sub("", line) for line in f):
                return True
    return False
# Every env server's socket, and a router-free session on each, before anything is stopped.
while not (sockets := sorted(glob.glob(f"{socket_dir}/*-env*.sock"))) or not env_made():
    assert time.monotonic() < deadline, f"no env server socket in {socket_dir} or no env made in {run_dir}/logs"
    time.sleep(0.05)
sessions = [zenoh.open(zenoh_config("peer", [], [f"unixsock-stream/{s}"], False)) for s in sockets]
def counts():
    network = local = 0
    for session in sessions:
        replies = query_status(session, "*", 5.0)
        assert replies, "an env server did not answer its status over its socket"
        network += sum(r.steps_network for r in replies)
        local += sum(r.steps_local for r in replies)
    return network, local
counts()  # the first query of a session resolves its route; the ones below are quick
workers, learners = pids("autombpo-worker"), pids("autombpo-learne")
assert workers and len(learners) == 1, f"workers {workers}, learners {learners}: the job is not running"
learner = learners[0]
for w in workers:
    os.kill(w, signal.SIGSTOP)
try:
    network0, local0 = counts()
    os.kill(learner, signal.SIGSTOP)
    try:
        for w in workers:
            os.kill(w, signal.SIGCONT)
        stopped = time.monotonic()
        while (c := counts())[1] < local0 + 20 and time.monotonic() < stopped + 7:
            time.sleep(0.05)
        network, local = c
        held = time.monotonic() - stopped
    finally:
        os.kill(learner, signal.SIGCONT)
finally:
    for w in workers:
        os.kill(w, signal.SIGCONT)
print(f"with the router stopped {held:.1f} s the env servers served {local - local0} steps on their unix sockets "
      f"({local} in all so far) and {network - network0} through the router ({network} in all so far)")
assert local - local0 >= 20, "fewer than 20 steps in 7 s with the router stopped"
assert network == 0, "steps came in on an env server's network session"
PY
}
# A requeued job waits two minutes before it may start again (Slurm's BeginTime); the test lets
# it start as soon as it is pending.
release_requeued() {
    pending() { [ "$(job_state "$1")" = PENDING ]; }
    wait_for 120 "job $1 pending again after its requeue" pending "$1"
    ctl scontrol update JobId="$1" StartTime=now
}

test_smoke() {
    local run_dir="$WORK/runs/smoke" job start wall head i
    local -a before
    rm -rf "$run_dir"
    for i in $(seq 1 "$NODES"); do before[i]="$(link_bytes "$i")"; done
    start=$(date +%s)
    job="$(SLOTS=2 submit "$run_dir")"
    say "smoke: job $job on ${node_names[*]}"
    # Steps are bound to their CPUs: an env server's step asks for one.
    env_cpus() { local pid; pid="$(pgrep -u "$USER_NAME" -x autombpo-env-se | head -n 1)"; [ -n "$pid" ] && hasline '^Cpus_allowed_list:' "/proc/$pid/status" && grep '^Cpus_allowed_list:' "/proc/$pid/status" | awk '{print $2}' >"$WORK/env-cpus"; }
    wait_for 300 "an env server of job $job" env_cpus
    # Env steps on their node, as tests/hosts.rs shows them: with the learner, the router, stopped
    # (SIGSTOP), the env servers go on serving the workers beside them, and no step ever comes in
    # on an env server's network session. Their own step counts, by session, are read over each
    # one's unix socket (autombpo-env-status), which needs no router. The work is held open by a
    # condition, not a window: the workers are stopped the moment the baseline's env is made
    # (before its episode of 200 exploration steps and more), the router is stopped, the workers
    # go on, and the local count must grow while the router stays stopped (at most 7 s: below the
    # 10 s Zenoh lease).
    router_stopped_check "$run_dir" "/tmp/autombpo-$USER_NAME-$job" >"$WORK/router-stopped" 2>&1 \
        || { cat "$WORK/router-stopped"; show_logs "$job" "$run_dir"; fail "with the router stopped the env servers served the workers beside them no steps: their steps go through the router"; }
    say "smoke: $(cat "$WORK/router-stopped")"
    expect_completed "$job" "$run_dir"
    wall=$(( $(date +%s) - start ))
    hasline "JobId=$job .*JobState=COMPLETED" "$WORK/slurm/jobcomp.txt" || fail "job $job is not COMPLETED in the job completion log"
    check_run "$run_dir"
    [[ "$(cat "$WORK/env-cpus")" =~ ^[0-9]+$ ]] || fail "an env server's step may run on CPUs $(cat "$WORK/env-cpus"), not the one it asked for"
    head="$(job_field "$job" BatchHost)"
    [ "$head" = amn1 ] || fail "the head of job $job is $head, not amn1"
    hasline "assigned" "$run_dir/logs/learner.log" || fail "the learner handed out nothing"
    local workers=("${node_names[@]:1}") node steps=0 n episodes_line="" routed=0
    [ "${#workers[@]}" -gt 0 ] || workers=(amn1)
    for node in "${workers[@]}"; do
        local log="$run_dir/logs/worker-$node.log"
        [ -s "$log" ] || fail "no worker log of $node"
        hasline "env made.*direct=true" <(plain "$log") || fail "the worker on $node made no env over its direct link"
        ! hasline "env made.*direct=false" <(plain "$log") || fail "an env of the worker on $node went through the router"
        ! hasline "env lost" "$log" || fail "the worker on $node lost its env server in a run without faults"
        n="$(plain "$log" | grep -c 'episode done' || true)"
        episodes_line="$episodes_line $node:$n"
        steps=$(( steps + $(plain "$log" | grep -o 'env_steps=[0-9]*' | awk -F= '{n += $2} END {print n + 0}') ))
    done
    for i in $(seq 2 "$NODES"); do routed=$(( routed + $(link_bytes "$i") - before[i] )); done
    local router=$(( $(link_bytes 1) - before[1] ))
    hasline "warning: 4 worker slots, but a stage of this run keeps 2 busy" "$WORK/jobs/job-$job.log" \
        || [ "$NODES" -lt 3 ] || fail "the job did not warn about its idle slots"
    say "smoke: job $job COMPLETED in ${wall}s; episodes per node:$episodes_line; $steps training env steps; bytes through the workers' links $routed ($(( routed / (steps > 0 ? steps : 1) )) per env step), through the head's $router; env server bound to CPU $(cat "$WORK/env-cpus")"
    # A routed step would cross its worker's link twice (request and reply, each with IP, UDP and
    # QUIC headers: over 100 bytes a step); what the links carried is the control traffic
    # (assignments, hyper-states, trajectories, metrics, keep-alives), which the counters see.
    [ "$NODES" -lt 2 ] || [ "$routed" -gt 0 ] || fail "no bytes through the workers' links: the counters see nothing"

    # A resubmitted job of the finished run ends at once and leaves the run as it was.
    local before_sum after_sum job2
    before_sum="$(cd "$run_dir" && find . -type f ! -path './logs/*' ! -path './zenoh/*' ! -name slurm-job -exec sha256sum {} + | sort)"
    job2="$(submit "$run_dir")"
    expect_completed "$job2" "$run_dir" 300
    after_sum="$(cd "$run_dir" && find . -type f ! -path './logs/*' ! -path './zenoh/*' ! -name slurm-job -exec sha256sum {} + | sort)"
    [ "$before_sum" = "$after_sum" ] || fail "the resubmitted job changed the finished run"
    hasline "the run is finished" "$run_dir/logs/learner.log" || fail "the resubmitted learner did not say the run is finished"
    say "smoke: passed (resubmission $job2 left the finished run alone)"
}

test_node_lost() {
    local run_dir="$WORK/runs/node-lost" job episode lost=$NODES
    with_baseline "$run_dir"
    job="$(submit "$run_dir")"
    local log="$run_dir/logs/worker-amn$lost.log" pids trains=0
    trainings() { plain "$log" 2>/dev/null | grep 'assignment' | grep -c 'mode=Train' || true; }
    # The node's processes are frozen (SIGSTOP) once it holds a training episode, and the episode
    # is read off its frozen worker's log: a frozen worker submits nothing, so the episode is
    # still held when the node dies. One it finished before the freeze lets the node go on until
    # it holds the next.
    while :; do
        more_trainings() { [ "$(trainings)" -gt "$trains" ]; }
        wait_for 300 "a training episode on amn$lost (job $job)" more_trainings
        mapfile -t pids < <(ip netns pids "$P-n$lost")
        kill -STOP "${pids[@]}"
        trains="$(trainings)"
        episode="$(plain "$log" | grep 'assignment' | grep 'mode=Train' | tail -n 1 | grep -o 'episode=[0-9]*' | cut -d= -f2)"
        plain "$log" | hasline -E "episode done.* episode=$episode( |$)" || break
        say "node_lost: amn$lost had finished episode $episode when it was frozen; waiting for its next"
        kill -CONT "${pids[@]}"
    done
    # The node dies: its slurmd and every process of the job on it, at once.
    echo "amn$lost" >"$WORK/killed-node"
    kill -9 "${pids[@]}"
    # What slurmctld does once the node misses SlurmdTimeout, at once: the job is told of it now.
    ctl scontrol update NodeName="amn$lost" State=DOWN Reason="lost in test-cluster"
    say "node_lost: killed node amn$lost (slurmd and the job's processes) while it held episode $episode; it is DOWN"
    expect_completed "$job" "$run_dir"
    check_run "$run_dir"
    plain "$run_dir/logs/learner.log" | hasline "worker left; its episodes go back to the queue worker=\"worker-$job-amn$lost\" lost=\[$episode\]" \
        || fail "the learner did not see the lost worker leave with episode $episode"
    plain "$run_dir/logs/learner.log" | grep "assigned episode=$episode worker=" | hasline -v "worker=worker-$job-amn$lost" \
        || fail "episode $episode was not handed to another worker after amn$lost was lost"
    start_slurmd "$lost"
    rm -f "$WORK/killed-node"
    # With ReturnToService=2 the node comes back by itself once its slurmd registers; the RESUME
    # is for when it has not yet, and Slurm refuses it ("Invalid node state") when it already has.
    ctl scontrol update NodeName="amn$lost" State=RESUME 2>/dev/null || true
    wait_for 120 "amn$lost back in service" all_idle
    say "node_lost: passed (job $job COMPLETED without amn$lost; episode $episode run again elsewhere)"
}

# hold_run RUN_DIR: the run held open wherever it is, whatever the machine's speed: its workers
# frozen (SIGSTOP), so that nothing more is submitted, the run checked unfinished, every env
# server gone (their restart loops stopped, the servers killed), the workers let go on. They then
# wait for an env server, and no episode can end.
hold_run() {
    local workers
    workers="$(pgrep -u "$USER_NAME" -x autombpo-worker | tr '\n' ' ')"
    [ -n "$workers" ] || fail "no worker of the run in $1 to hold"
    # shellcheck disable=SC2086
    kill -STOP $workers
    # shellcheck disable=SC2086
    if hasline '"finished": true' "$1/state.json"; then kill -CONT $workers; fail "the run in $1 finished before the test could hold it"; fi
    # shellcheck disable=SC2086
    pkill -STOP -u "$USER_NAME" -f "respawn.sh $ROOT/.venv/bin/autombpo-env-server" || { kill -CONT $workers; fail "no env server's restart loop found"; }
    # shellcheck disable=SC2086
    pkill -KILL -u "$USER_NAME" -x autombpo-env-se || { kill -CONT $workers; fail "no env server found"; }
    # shellcheck disable=SC2086
    kill -CONT $workers
}

# test_requeue (the learner drained at the time limit and killed mid-stage) and test_join (a
# worker-only job joins a running run): scripts/test_cluster_supervised.sh.
# shellcheck source=scripts/test_cluster_supervised.sh
source "$ROOT/scripts/test_cluster_supervised.sh"
# test_scale (many real workers against one learner): scripts/test_cluster_scale.sh.
# shellcheck source=scripts/test_cluster_scale.sh
source "$ROOT/scripts/test_cluster_scale.sh"

test_two_jobs() {
    local a="$WORK/runs/two-a" b="$WORK/runs/two-b" ja jb
    with_baseline "$a"
    with_baseline "$b"
    # Both heads on amn1, one CPU of each node apiece, the same run name.
    ja="$(submit "$a" --nodes=2 --cpus-per-task=1 -w amn1,amn2)"
    jb="$(submit "$b" --nodes=2 --cpus-per-task=1 -w amn1,amn2)"
    expect_completed "$ja" "$a"
    expect_completed "$jb" "$b"
    # At once: each learner's life (its log's first and last time stamps) overlaps the other's.
    python3 - "$a/logs/learner.log" "$b/logs/learner.log" <<'PY' || fail "jobs $ja and $jb did not run at once"
import re, sys
stamp = re.compile(r"^(?:\x1b\[[0-9;]*m)*(\d{4}-\d\d-\d\dT[0-9:.]+Z)")
spans = []
for path in sys.argv[1:]:
    stamps = [m.group(1) for m in map(stamp.match, open(path, errors="replace")) if m]
    assert stamps, f"{path}: no time-stamped line"
    spans.append((min(stamps), max(stamps)))
(a0, a1), (b0, b1) = spans
assert a0 < b1 and b0 < a1, f"learner lives {spans} do not overlap"
PY
    check_run "$a"
    check_run "$b"
    local j own other
    for pair in "$ja:$jb:$a" "$jb:$ja:$b"; do
        IFS=: read -r j other own <<<"$pair"
        # Positive controls: the learner's log names its own job's worker, the worker's its own
        # job's env server; then neither names a process of the other job.
        plain "$own/logs/learner.log" | hasline "worker-$j-amn2" || fail "job $j's learner never saw its own worker"
        ! plain "$own/logs/learner.log" | hasline -E "(worker|env)-$other-amn" || fail "job $j's learner saw job $other's processes"
        plain "$own/logs/worker-amn2.log" | hasline -E "env made.*server=\"?env-$j-amn" || fail "job $j's worker made no env on its own env servers"
        ! plain "$own/logs/worker-amn2.log" | hasline -E "(worker|env)-$other-amn" || fail "job $j's worker saw job $other's processes"
    done
    say "two_jobs: passed (jobs $ja and $jb, heads both on amn1, ports $(grep -o 'quic/amn1:[0-9]*' "$WORK/jobs/job-$ja.log" | tail -n 1) and $(grep -o 'quic/amn1:[0-9]*' "$WORK/jobs/job-$jb.log" | tail -n 1))"
}

test_scancel() {
    local run_dir="$WORK/runs/scancel" job t0
    with_baseline "$run_dir"
    job="$(submit "$run_dir")"
    training() { plain "$run_dir"/logs/worker-*.log 2>/dev/null | grep 'assignment' | hasline 'mode=Train'; }
    wait_for 300 "a training episode in job $job" training
    # Inside an episode a lost env waits for a server ("waiting for an env server"); between
    # episodes the next one's env does ("no env server yet"): where the kill lands decides which.
    # Only lines written after the kill count (a worker may have waited so at its start too).
    env_waits() { plain "$run_dir"/logs/worker-*.log 2>/dev/null | grep -c -e 'waiting for an env server' -e 'no env server yet' || true; }
    local waits_before
    waits_before="$(env_waits)"
    # Every env server gone, the run held open (hold_run).
    hold_run "$run_dir"
    waiting() { [ "$(env_waits)" -gt "$waits_before" ]; }
    wait_for 120 "a worker of job $job waiting for an env server" waiting
    t0=$(date +%s)
    ctl scancel "$job"
    if ! wait_until_gone "$(( t0 + KILL_WAIT - 1 ))"; then
        fail "processes of job $job still ran $KILL_WAIT s (KillWait) after scancel: $(cat "$WORK/last-procs")"
    fi
    say "scancel: every process of job $job ended $(( $(date +%s) - t0 ))s after scancel (KillWait ${KILL_WAIT}s); the last: $(cut -c 1-80 "$WORK/last-procs" 2>/dev/null | tr '\n' ';')"
    [ "$(wait_job "$job" 120)" = CANCELLED ] || fail "job $job is not CANCELLED"
    local job2
    job2="$(submit "$run_dir")"
    expect_completed "$job2" "$run_dir"
    check_run "$run_dir"
    plain "$run_dir/logs/learner.log" | hasline 'resumed run' || fail "the resubmitted learner did not resume"
    say "scancel: passed (resubmission $job2 resumed and completed)"
}
# wait_until_gone EPOCH: whether every process of the test user ended before EPOCH; the last
# ones seen go to $WORK/last-procs.
wait_until_gone() {
    local procs
    while procs="$(pgrep -u "$USER_NAME" -a)"; do
        echo "$procs" >"$WORK/last-procs"
        [ "$(date +%s)" -lt "$1" ] || return 1
        sleep 0.5
    done
}

# The states of a job array's tasks, sorted, once each.
array_states() { ctl scontrol show job "$1" 2>/dev/null | grep -o 'JobState=[A-Z_]*' | cut -d= -f2 | sort -u | tr '\n' ' '; }
# wait_array JOB SECONDS: until no task of the array is waiting or running; fails unless every
# task COMPLETED.
wait_array() {
    local deadline=$(( $(date +%s) + $2 )) states
    while states="$(array_states "$1")"; [[ "$states" =~ PENDING|CONFIGURING|RUNNING|COMPLETING|REQUEUED ]]; do
        if [ "$(date +%s)" -ge "$deadline" ]; then
            ctl scancel "$1" || true
            fail "job array $1 still ${states}after $2 s"
        fi
        sleep 1
    done
    [ "$states" = "COMPLETED " ] || { tail -n 20 "$WORK"/jobs/study-"$1"_*.log; fail "job array $1 ended ${states}"; }
}

# study_head RUN [SNAKEMAKE_ARG...]: the study's workflow at smoke scale on the cluster, its
# snakemake (the Slurm executor) behind the study's secure router (autombpo_study.router), both
# as the user on the controller's host, in the background; its output in $WORK/study-head-RUN.log,
# its pid in $head. Units of one CPU, so that two share a node.
study_head() {
    local run="$1"
    shift
    as_user_viewing env HOME="$WORK/home" "$ROOT/.venv/bin/python" -m autombpo_study.router \
        --secrets "$WORK/study-secrets" --host amctl --bundles "$WORK/study/zenoh" --bin "$ROOT/target/debug" -- \
        --profile "$ROOT/workflow/profiles/slurm" --configfile "$ROOT/workflow/check.yaml" --directory "$WORK/study" \
        --config study="$WORK/study/study" out="$WORK/study/study-results" bin="$ROOT/target/debug" slots=1 \
        "$@" >"$WORK/study-head-$run.log" 2>&1 &
    head=$!
}
# wait_head SECONDS: until the head's snakemake exits; its exit status in $head_rc.
wait_head() {
    local deadline=$(( $(date +%s) + $1 ))
    while kill -0 "$head" 2>/dev/null; do
        [ "$(date +%s)" -lt "$deadline" ] || { kill "$head"; fail "the study's snakemake still running after $1 s"; }
        sleep 1
    done
    head_rc=0
    wait "$head" || head_rc=$?
}
# study_probe CONFIG: whether train-s1's learner is seen through the study's router from amn1,
# logged in with CONFIG.
study_probe() {
    ip netns exec "$P-n1" "$ROOT/target/debug/autombpo-monitor" --run study-protocol-1-train-s1 --probe learner/learner \
        --zenoh-config "$1" >>"$WORK/study-probes.log" 2>&1
}
# unit_pids PATTERN: the user's processes whose command line matches PATTERN.
unit_pids() { pgrep -u "$USER_NAME" -f "$1" | tr '\n' ' '; }

test_study() {
    # The study's workflow through Snakemake's Slurm executor at smoke scale, in one go: the
    # reward baseline, MBPO's first chunk and a training run with the trained controller's chunk
    # after it. The chunk's learner is killed once (its unit fails and is retried); the training
    # run's first attempt is held until its 1-minute time limit kills it, and its retry resumes
    # from the run dir. The chunk lands meanwhile, and the controller's chunk follows the retried
    # training run. Then the workflow again: nothing is left to run.
    local check="$WORK/study" docs="$WORK/study/study/protocol-1" rc pids p killed="" held="" timed_out="" deadline
    local packed="" probed="" bundles="$WORK/study/zenoh"
    rm -rf "$check" "$WORK/study-secrets"
    mkdir -p "$check"
    # The study's router takes client learners: the test secrets with a learner line.
    cp -r "$secrets" "$WORK/study-secrets"
    echo "learner:$(openssl rand -hex 16)" >>"$WORK/study-secrets/credentials.txt"
    chown -R "$USER_NAME" "$check" "$WORK/study-secrets"
    study_head first --set-resources train:runtime=1 -- study/protocol-1/results/mbpo/c0.json study/protocol-1/results/autombpo-s1/c0.json
    deadline=$(( $(date +%s) + TIMEOUT ))
    while kill -0 "$head" 2>/dev/null; do
        [ "$(date +%s)" -lt "$deadline" ] || { kill "$head"; fail "the study's snakemake still running after $TIMEOUT s"; }
        # Two units' jobs running on one node at once: no unit holds a node of its own.
        [ -n "$packed" ] || ! ctl squeue -h -t R -o %N | sort | uniq -d | grep -q . || packed=1
        # The training run's learner, reached through the router with the monitor's credentials,
        # not without them; then with them again, so the refusal was not the learner gone.
        if [ -z "$probed" ] && [ -n "$(unit_pids "autombpo-learner train .*study-protocol-1-train-s1")" ] && study_probe "$bundles/monitor/monitor.json5"; then
            sed '/usrpwd/d' "$bundles/monitor/monitor.json5" >"$WORK/study-no-password.json5"
            ! study_probe "$WORK/study-no-password.json5" || fail "a monitor without a password reached train-s1's learner through the study's router"
            study_probe "$bundles/monitor/monitor.json5" || fail "train-s1's learner, seen through the study's router, was gone before the refusal was checked"
            probed=1
        fi
        if [ -z "$killed" ] && pids="$(unit_pids "autombpo-learner baseline .*study-protocol-1-mbpo-c0")" && [ -n "$pids" ]; then
            # shellcheck disable=SC2086
            kill -KILL $pids && killed=1
        fi
        # The first attempt's worker of the training run stopped, so that only the time limit
        # ends it; once those processes are gone, the retry runs free.
        if [ -z "$timed_out" ]; then
            pids="$(unit_pids "autombpo-worker --run study-protocol-1-train-s1 ")"
            # shellcheck disable=SC2086
            [ -z "$pids" ] || { kill -STOP $pids; held="$held $pids"; }
            if [ -n "$held" ]; then
                timed_out=1
                for p in $held; do kill -0 "$p" 2>/dev/null && timed_out=""; done
            fi
        fi
        sleep 0.5
    done
    wait "$head" && rc=0 || rc=$?
    [ -n "$killed" ] && [ -n "$timed_out" ] || fail "the test neither killed mbpo/c0's learner nor held train-s1 to its time limit ($WORK/study-head-first.log)"
    [ "$rc" = 0 ] || fail "the snakemake failed ($rc): $(tail -n 30 "$WORK/study-head-first.log")"
    [ -n "$packed" ] || fail "no two units ran on one node at once"
    [ -n "$probed" ] || fail "train-s1's learner was never seen through the study's router"
    say "study: the units behind one router (QUIC, TLS, passwords): two on one node at once; a monitor without a password refused"
    [ "$(grep -c "Trying to restart job" "$WORK/study-head-first.log")" -ge 2 ] || fail "mbpo/c0 and train-s1 were not both retried: $(tail -n 30 "$WORK/study-head-first.log")"
    say "study: mbpo/c0 retried after its learner was killed; train-s1 retried after its time limit; everything landed"
    study_head again -n -- study/protocol-1/results/mbpo/c0.json study/protocol-1/results/autombpo-s1/c0.json
    wait_head "$TIMEOUT"
    [ "$head_rc" = 0 ] || fail "the dry run failed ($head_rc): $(tail -n 30 "$WORK/study-head-again.log")"
    hasline "Nothing to be done" "$WORK/study-head-again.log" || fail "the workflow would run units again: $(tail -n 30 "$WORK/study-head-again.log")"
    python3 - "$docs" <<'PY' || fail "the study's units left no results in $check"
import json, math, pathlib, sys
docs = pathlib.Path(sys.argv[1])
assert '"finished": true' in (docs / "train-s1/state.json").read_text(), "train-s1 not finished"
for arm, key in (("mbpo", "runs"), ("autombpo-s1", "controller_runs")):
    result = json.loads((docs / f"results/{arm}/c0.json").read_text())
    runs = result[key]
    seeds = result["seeds"] if key == "runs" else [r["seed"] for r in runs]
    returns = runs if key == "runs" else [r["returns"] for r in runs]
    assert sorted(seeds) == list(range(3000, 3008)), f"{arm}: seeds {seeds}"
    assert all(r and all(math.isfinite(x) for x in r) for r in returns), f"{arm}: returns {returns}"
# Each unit that landed has its own record, naming the machine that ran it, described; the
# training run's names each attempt's (the one that timed out, the one that finished).
records = sorted(str(p.relative_to(docs / "units")) for p in (docs / "units").rglob("*.json"))
assert records == ["autombpo-s1/c0.json", "mbpo/c0.json", "train-s1.json"], f"records: {records}"
attempts = json.loads((docs / "units" / "train-s1.json").read_text())["machines"]
assert len(attempts) == 2, f"train-s1's attempts: {attempts}"
for name in records:
    record = json.loads((docs / "units" / name).read_text())
    for ident in record["machines"]:
        assert json.loads((docs.parent / "machines" / f"{ident}.json").read_text())["cpu"], name
PY
    say "study: the workflow on the Slurm executor: a retried unit, a timed-out one that stalled nothing and was retried; then nothing left to run"
}

# The nodes whose slurmd has gone or that slurmctld finds not responding (its state ends in
# `*`), but for the one node_lost killed.
lost_slurmds() {
    local node pid
    for node in "${node_names[@]}"; do
        [ "$node" != "$(cat "$WORK/killed-node" 2>/dev/null)" ] || continue
        pid="$(cat "$WORK/slurm/slurmd-$node.pid" 2>/dev/null || true)"
        if ! { [ -n "$pid" ] && kill -0 "$pid" 2>/dev/null; } || ctl sinfo -h -n "$node" -N -o '%t' 2>/dev/null | hasline '\*$'; then
            echo "$node"
        fi
    done
}
# run_test T: test T in a subshell (its `fail` ends only the subshell), errexit on inside.
run_test() {
    local rc t0=$(date +%s)
    set +e
    ( set -e; "test_$1" )
    rc=$?
    set -e
    say "test $1: $(( $(date +%s) - t0 ))s"
    return "$rc"
}

# reboot LABEL NODE...: what a rebooted node is, as it were: everything in its namespace
# killed, its slurmd started anew; then the test user's jobs cancelled and gone.
reboot() {
    local label="$1" node pids
    shift
    say "$label: the slurmd of $* gone or not answering; the nodes:"
    show_nodes
    for node in "$@"; do
        pids="$(ip netns pids "$P-n${node#amn}" 2>/dev/null || true)"
        # shellcheck disable=SC2086
        [ -z "$pids" ] || kill -9 $pids 2>/dev/null || true
        start_slurmd "${node#amn}"
        ctl scontrol update NodeName="$node" State=RESUME 2>/dev/null || true
    done
    rm -f "$WORK/killed-node"
    ctl scancel -u "$USER_NAME" 2>/dev/null || true
    wait_until_gone "$(( $(date +%s) + 2 * KILL_WAIT ))" || fail "processes of $USER_NAME still ran after scancel: $(cat "$WORK/last-procs")"
    wait_for 120 "$* back in service" all_idle
    say "$label: restarted the slurmd of $*"
}

# A slurmd that died or stopped answering is a daemon of Slurm's own lost: slurmd runs as root,
# out of reach of the recipe's processes (they run as amtest), so that is this machine's doing
# (a crash, the OOM killer, a starved VM), not the recipe's: once in CI a node's slurmd (Debian's
# 22.05.8) segfaulted in libc as two jobs launched their steps on it (the kernel's log says so).
# Its node is rebooted before the next test, and a test that failed with it runs once more on
# the whole cluster; any other failure, or a second one, fails.
# Every test runs even when one before it failed (each on a whole, idle cluster: what a failed
# test left running is cancelled first); the failures are listed together at the end.
started=$(date +%s)
failed=()
for t in $TESTS; do
    declare -F "test_$t" >/dev/null || fail "no test $t (tests: smoke node_lost requeue join two_jobs scancel study)"
done
# settle LABEL: the test user's jobs cancelled and their processes gone, lost slurmds restarted,
# every node idle; whether that worked.
settle() {
    local lost
    ctl scancel -u "$USER_NAME" 2>/dev/null || true
    wait_until_gone "$(( $(date +%s) + 2 * KILL_WAIT ))" || { say "$1: processes of $USER_NAME still ran after scancel: $(cat "$WORK/last-procs")"; return 1; }
    # The node a failed node_lost killed is down too, though lost_slurmds leaves it out.
    lost="$( { lost_slurmds; cat "$WORK/killed-node" 2>/dev/null || true; } | sort -u | tr '\n' ' ')"
    [ -z "${lost// /}" ] || ( reboot "$1" $lost ) || return 1
    all_idle || ( wait_for 120 "all $NODES nodes idle ($1): $(ctl sinfo -N -h -o '%N %T %E' 2>&1 | tr '\n' ';') $(show_nodes | tr '\n' ' ')" all_idle )
}
for t in $TESTS; do
    settle "before test $t" || { failed+=("$t (the cluster could not be made whole before it)"); continue; }
    run_test "$t" && continue
    lost="$(lost_slurmds | tr '\n' ' ')"
    if [ -z "$lost" ]; then
        failed+=("$t")
        continue
    fi
    ( reboot "test $t failed" $lost $(cat "$WORK/killed-node" 2>/dev/null || true) ) || { failed+=("$t (and its nodes could not be rebooted)"); continue; }
    say "running test $t once more"
    run_test "$t" || failed+=("$t (twice; the first time a slurmd was lost)")
done
if [ "${#failed[@]}" -gt 0 ]; then
    echo "test-cluster: FAILED: ${#failed[@]} of $(wc -w <<<"$TESTS") tests ($(( $(date +%s) - started ))s); each one's reason is above:" >&2
    printf '  %s\n' "${failed[@]}" >&2
    exit 1
fi
say "passed: $TESTS ($(( $(date +%s) - started ))s)"
