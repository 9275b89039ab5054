# Sourced by scripts/test_cluster.sh (its helpers: submit, with_baseline, check_run, ...):
# test_scale (issue 49, item 8), many real worker processes against one learner, which is also
# the job's router. SCALE_WORKERS (32) worker processes of one slot each, half on amn2 and half
# on amn3, beside two env servers a node; a run of one stage of SCALE_WORKERS smoke episodes, so
# that every worker takes one. It checks that every episode ran exactly once and reports what a
# user sizing a cluster asks: the act round trip (p50, p99) of every hyper-step, the learner's
# (and so the router's) CPU time and peak RSS, a worker's and an env server's, and how fast the
# learner handed the episodes out. The figures go to $WORK/scale.json (deploy/README.md).

test_scale() {
    local run_dir="$WORK/runs/scale" n="${SCALE_WORKERS:-32}" per job
    per=$(( n / 2 ))
    [ $(( per * 2 )) = "$n" ] || fail "SCALE_WORKERS=$n: an even number, half on each worker node"
    with_baseline "$run_dir"
    job="$(LEARNER_ARGS="--set learner.episodes_per_stage=$n --set learner.total_episodes=$n" \
        SLOTS="$per" WORKERS="$per" ENV_SERVERS=2 MEM=6G submit "$run_dir")"
    say "scale: job $job, $n worker processes on amn2 and amn3, one stage of $n episodes"
    expect_completed "$job" "$run_dir"
    check_run "$run_dir" 1 "$n"
    # Sized for its 16 processes a node at their measured peaks, the job is given enough.
    ! plain "$WORK/jobs/job-$job.log" | hasline 'warning: --mem' || fail "$(plain "$WORK/jobs/job-$job.log" | grep 'warning: --mem')"
    "$ROOT/.venv/bin/python" - "$run_dir" "$n" "$WORK/scale.json" <<'PY' || fail "the scale run's figures ($run_dir)"
import glob, json, re, statistics, sys
from datetime import datetime
from pathlib import Path
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

run, n, out = Path(sys.argv[1]), int(sys.argv[2]), Path(sys.argv[3])
ansi = re.compile(r"\x1b\[[0-9;]*m")
def lines(path):
    return [ansi.sub("", l) for l in Path(path).read_text(errors="replace").splitlines()]
def usage(line):
    return {k: float(v) for k, v in re.findall(r"(cpu_secs|peak_rss_mib)=([0-9.]+)", line)}

workers = sorted(glob.glob(f"{run}/logs/worker-amn*-*.log"))
assert len(workers) == n, f"{len(workers)} worker logs, not {n}"
ids, worker_usage = set(), []
for log in workers:
    done = [l for l in lines(log) if "worker done" in l]
    assert done, f"{log}: the worker did not finish"
    worker_usage.append(usage(done[-1]))
    ids.update(re.findall(r"worker done worker=(\S+)", done[-1]))
assert len(ids) == n, f"{len(ids)} distinct workers finished, not {n}"
learner = lines(run / "logs/learner.log")
learner_done = [usage(l) for l in learner if "learner done" in l]
assert learner_done, "the learner logged no usage as it exited"
# The workers that took an episode: every one of them, each exactly one.
takers = [re.search(r"worker=(\S+)", l).group(1) for l in learner if "assigned episode=" in l]
assert len(takers) == n and len(set(takers)) == n, f"episodes handed to {len(set(takers))} workers ({len(takers)} handed out)"
stamps = [datetime.fromisoformat(l.split()[0].rstrip("Z")) for l in learner if "assigned episode=" in l]
spread = (max(stamps) - min(stamps)).total_seconds()
envs = [usage(l) for log in glob.glob(f"{run}/logs/env-*.log") for l in lines(log) if "stopped cpu_secs=" in l]
acts = []
for events in glob.glob(f"{run}/tensorboard/train/episode-*"):
    acc = EventAccumulator(events, size_guidance={"scalars": 0})
    acc.Reload()
    if "hyper_step/perf/act_ms" in acc.Tags()["scalars"]:
        acts += [e.value for e in acc.Scalars("hyper_step/perf/act_ms")]
assert acts, "no act round trip recorded (hyper_step/perf/act_ms)"
acts.sort()
pct = lambda q: acts[min(len(acts) - 1, int(q * len(acts)))]
fig = {
    "workers": n,
    "episodes": n,
    "acts": len(acts),
    "act_ms_p50": round(pct(0.50), 2),
    "act_ms_p99": round(pct(0.99), 2),
    "act_ms_max": round(acts[-1], 2),
    "assign_spread_secs": round(spread, 2),
    "learner_router": learner_done[-1],
    "worker_peak_rss_mib_max": max(u["peak_rss_mib"] for u in worker_usage),
    "worker_peak_rss_mib_median": round(statistics.median(u["peak_rss_mib"] for u in worker_usage), 1),
    "worker_cpu_secs_median": round(statistics.median(u["cpu_secs"] for u in worker_usage), 2),
    "env_servers": len(envs),
    "env_server_peak_rss_mib_max": max((u["peak_rss_mib"] for u in envs), default=None),
}
out.write_text(json.dumps(fig, indent=1) + "\n")
print(" ".join(f"{k}={v}" for k, v in fig.items()))
PY
    say "scale: passed ($(tr -d '\n ' <"$WORK/scale.json"))"
}
