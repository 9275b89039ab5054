#!/usr/bin/env bash
# make test-cluster: the Slurm recipe as a cluster runs it, on this machine. Installs Slurm and
# munge from Debian's packages where they are missing (root), starts a one-node cluster
# (munged, slurmctld and slurmd on loopback, config written under target/test-cluster), makes a
# test CA and credentials, submits deploy/slurm/autombpo.sbatch unchanged with PRESET=smoke
# (only its variables and the allocation's size set), waits for the job, and checks the run dir:
# baseline, stages, checkpoints, every process's log, and the job's state COMPLETED in
# scontrol. Then it resubmits the same run dir: the finished run must end at once, untouched.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export LIBTORCH_USE_PYTORCH=1 PATH="$ROOT/.venv/bin:$PATH"
WORK="$ROOT/target/test-cluster"
TIMEOUT="${TEST_CLUSTER_TIMEOUT:-1800}"
fail() { echo "test-cluster: FAILED: $*" >&2; exit 1; }

if ! command -v sbatch >/dev/null || ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    [ "$(id -u)" = 0 ] || fail "Slurm is not installed and this is not root: apt-get install slurm-wlm munge"
    echo "test-cluster: installing slurm-wlm and munge"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
fi
[ "$(id -u)" = 0 ] || fail "the one-node cluster's daemons run as root"
cargo build --quiet --workspace --bins

# A fresh cluster: daemons of an earlier try are stopped, its state removed.
stop_cluster() {
    for pidfile in "$WORK"/slurm/*.pid; do
        [ -f "$pidfile" ] && kill "$(cat "$pidfile")" 2>/dev/null || true
    done
    [ -f "$WORK/munge/munged.pid" ] && kill "$(cat "$WORK/munge/munged.pid")" 2>/dev/null || true
    sleep 1
}
stop_cluster
rm -rf "$WORK"
# Job ids start at 1 again in a fresh cluster: no env-server socket of an earlier try may stand.
rm -f /tmp/autombpo-[0-9]*.sock /tmp/autombpo-[0-9]*.sock.lock
mkdir -p "$WORK"/{slurm/state,slurm/spool,munge,secrets,runs}
trap stop_cluster EXIT

# munge: a key of our own and a socket under $WORK, so nothing of the host's is touched.
dd if=/dev/urandom of="$WORK/munge/munge.key" bs=1024 count=1 status=none
chown munge:munge "$WORK/munge" "$WORK/munge/munge.key"
chmod 711 "$WORK/munge"
chmod 400 "$WORK/munge/munge.key"
export MUNGE_SOCKET="$WORK/munge/munge.socket"
runuser -u munge -- munged --key-file="$WORK/munge/munge.key" --socket="$MUNGE_SOCKET" \
    --pid-file="$WORK/munge/munged.pid" --log-file="$WORK/munge/munged.log" --seed-file="$WORK/munge/munged.seed"

host="$(hostname -s)"
# The recipe reaches the learner by its node's name, as on a real cluster: make it resolve here.
getent hosts "$host" >/dev/null || echo "127.0.0.1 $host" >>/etc/hosts
cpus="$(nproc)"
memory=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))
cat >"$WORK/slurm/slurm.conf" <<CONF
ClusterName=autombpo-test
SlurmctldHost=$host(127.0.0.1)
SlurmctldPort=${TEST_CLUSTER_CTLD_PORT:-6817}
SlurmdPort=${TEST_CLUSTER_SLURMD_PORT:-6818}
SlurmUser=root
AuthType=auth/munge
AuthInfo=socket=$MUNGE_SOCKET
CredType=cred/munge
StateSaveLocation=$WORK/slurm/state
SlurmdSpoolDir=$WORK/slurm/spool
SlurmctldPidFile=$WORK/slurm/slurmctld.pid
SlurmdPidFile=$WORK/slurm/slurmd.pid
SlurmctldLogFile=$WORK/slurm/slurmctld.log
SlurmdLogFile=$WORK/slurm/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$WORK/slurm/jobcomp.txt
SchedulerType=sched/builtin
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
MinJobAge=3600
MpiDefault=none
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$memory State=UNKNOWN
PartitionName=test Nodes=ALL Default=YES MaxTime=INFINITE State=UP
CONF
export SLURM_CONF="$WORK/slurm/slurm.conf"
slurmctld
slurmd
for _ in $(seq 1 60); do
    sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed)' && break
    sleep 1
done
sinfo -h -o %T | grep -qE '^(idle|mixed)' || fail "the node did not come up: $(sinfo 2>&1); see $WORK/slurm/*.log"
echo "test-cluster: one-node Slurm up ($host, $cpus CPUs)"

deploy/zenohd/make-test-certs.sh "$WORK/secrets" "$host" >/dev/null
run_dir="$WORK/runs/smoke"

# submit: the shipped script, its variables, one node of this machine's size; prints the job id.
submit() {
    sbatch --parsable --nodes=1 --cpus-per-task="$cpus" --output="$WORK/job-%j.log" \
        --export="ALL,AUTOMBPO_HOME=$ROOT,AUTOMBPO_BIN=$ROOT/target/debug,PRESET=smoke,RUN=cluster,RUN_DIR=$run_dir,SECRETS=$WORK/secrets,PORT=${TEST_CLUSTER_PORT:-7481},SLOTS_PER_NODE=2,ENV_SERVERS_PER_NODE=1,THREADS_PER_NODE=$cpus" \
        deploy/slurm/autombpo.sbatch
}
job_state() { scontrol show job "$1" 2>/dev/null | grep -o 'JobState=[A-Z_]*' | cut -d= -f2; }
# wait_job ID SECONDS: until the job leaves PENDING/RUNNING/COMPLETING; prints its state.
wait_job() {
    local deadline=$(( $(date +%s) + $2 )) state
    while state="$(job_state "$1")"; [[ "$state" =~ ^(PENDING|CONFIGURING|RUNNING|COMPLETING)$ ]]; do
        if [ "$(date +%s)" -ge "$deadline" ]; then
            scancel "$1" || true
            echo "TIMEOUT"
            return
        fi
        sleep 2
    done
    echo "$state"
}
show_logs() {
    for f in "$WORK"/job-*.log "$run_dir"/logs/*.log; do
        [ -f "$f" ] && { echo "== $f"; tail -n 15 "$f"; }
    done
    return 0
}

echo "test-cluster: sbatch deploy/slurm/autombpo.sbatch (PRESET=smoke), up to $TIMEOUT s"
start=$(date +%s)
job="$(submit)"
state="$(wait_job "$job" "$TIMEOUT")"
echo "test-cluster: job $job ended $state after $(( $(date +%s) - start )) s"
[ "$state" = COMPLETED ] || { show_logs; fail "job $job is $state, not COMPLETED"; }
grep -q "JobId=$job .*JobState=COMPLETED" "$WORK/slurm/jobcomp.txt" || fail "job $job is not COMPLETED in the job completion log"

python3 - "$run_dir" <<'PY' || fail "the run dir is not a finished run"
import json, pathlib, sys
run = pathlib.Path(sys.argv[1])
base = json.loads((run / "baseline.json").read_text())
assert base["curve"] and len(base["curve"]) == 2, f"baseline curve {base['curve']}"
state = json.loads((run / "state.json").read_text())
assert state["finished"] and state["stage"] == 2, f"state {state}"
stages = [json.loads(l) for l in (run / "stages.jsonl").read_text().splitlines()]
assert [s["stage"] for s in stages] == [0, 1], f"stages {[s['stage'] for s in stages]}"
assert sorted(e for s in stages for e in s["episodes"]) == [0, 1, 2, 3], "every episode once"
for f in ["checkpoints/best.ot", "checkpoints/current.ot", "baseline/state.json", "config.toml"]:
    assert (run / f).is_file(), f"{f} missing"
logs = sorted(p.name for p in (run / "logs").iterdir())
assert "learner.log" in logs and any(l.startswith("worker-") for l in logs) and any(l.startswith("env-") for l in logs), logs
for name in logs:
    assert (run / "logs" / name).stat().st_size > 0, f"{name} is empty"
print(f"test-cluster: run dir ok: baseline {[round(x, 1) for x in base['curve']]}, stages {len(stages)}, logs {logs}")
PY
grep -q "baseline" "$run_dir/logs/learner.log" && grep -q "assignment" "$run_dir/logs/worker-$host.log" \
    || fail "the logs do not show the baseline and the worker's assignments"
# The worker's envs are on the env server beside it, reached without the router.
worker_log="$(sed 's/\x1b\[[0-9;]*m//g' "$run_dir/logs/worker-$host.log")"
grep -q 'env made.*direct=true' <<<"$worker_log" || fail "the worker's envs were not made over its direct link"
if grep -q 'env made.*direct=false' <<<"$worker_log"; then
    fail "an env of the worker went through the router though its env server is beside it"
fi
# Nothing was killed, so no link may have dropped (zenoh's TLS-over-TCP link did, every few seconds).
if grep -q "env lost" "$run_dir"/logs/worker-*.log; then
    fail "a worker lost its env server in a run without faults: $(grep -m 3 'env lost' "$run_dir"/logs/worker-*.log)"
fi

# A resubmitted job of the finished run ends at once and leaves the run as it was.
before="$(cd "$run_dir" && find . -type f ! -path './logs/*' ! -path './zenoh/*' -exec sha256sum {} + | sort)"
job2="$(submit)"
state="$(wait_job "$job2" 300)"
[ "$state" = COMPLETED ] || { show_logs; fail "the resubmitted job $job2 is $state, not COMPLETED"; }
after="$(cd "$run_dir" && find . -type f ! -path './logs/*' ! -path './zenoh/*' -exec sha256sum {} + | sort)"
[ "$before" = "$after" ] || fail "the resubmitted job changed the finished run"
grep -q "the run is finished" "$run_dir/logs/learner.log" || fail "the resubmitted learner did not say the run is finished"
echo "test-cluster: passed (job $job COMPLETED, resubmission $job2 left the finished run alone)"
