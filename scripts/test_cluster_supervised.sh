# Sourced by scripts/test_cluster.sh (its helpers: submit, hold_run, release_requeued, ...): the
# tests of a supervised learner (issue 49): test_requeue, the drain at the time limit and the
# learner killed mid-stage; test_join, a worker-only job joining a running job's run.

# The env servers that hold_run stopped come back (their restart loops go on).
release_envs() {
    pkill -CONT -u "$USER_NAME" -f "respawn.sh $ROOT/.venv/bin/autombpo-env-server" || true
}
# in_flight LOG: the training episodes LOG's learner handed out and was not handed back.
in_flight() {
    local e
    for e in $(plain "$1" | grep 'assigned episode=' | grep 'mode=Train' | grep -o 'episode=[0-9]*' | cut -d= -f2 | sort -un); do
        plain "$1" | hasline "submission episode=$e status=Accepted" || echo "$e"
    done
}
# after FILE OFFSET: FILE from byte OFFSET on, plain.
after() { tail -c +"$(( $2 + 1 ))" "$1" | plain; }

test_requeue() {
    local run_dir="$WORK/runs/requeue" job log held offset before e
    log="$run_dir/logs/learner.log"
    with_baseline "$run_dir"
    job="$(submit "$run_dir")"
    up_times() { [ "$(cat "$WORK/jobs/job-$job.log" 2>/dev/null | grep -c 'the learner is up')" -ge "$1" ]; }
    wait_for 300 "job $job's learner up" up_times 1
    training() { plain "$run_dir"/logs/worker-*.log 2>/dev/null | grep 'assignment' | hasline 'mode=Train'; }
    wait_for 300 "a training episode in job $job" training
    # The time limit lands in stage 0 with its episodes held (hold_run: none can end until the
    # env servers come back), however late Slurm's timer sends USR1 (30-60 s).
    hold_run "$run_dir"
    [ ! -s "$run_dir/stages.jsonl" ] || { release_envs; fail "stage 0 of job $job ended before the test could hold it"; }
    held="$(in_flight "$log" | tr '\n' ' ')"
    [ -n "$held" ] || { release_envs; fail "no training episode in flight in job $job when it was held"; }
    ctl scontrol update JobId="$job" TimeLimit=$(( $(job_field "$job" RunTime | awk -F: '{print ($(NF-2)+0)*60 + $(NF-1)}') + 4 ))
    # Once the learner drains (or, were there no drain, the job is requeued), the held episodes
    # may go on.
    drain_or_gone() { plain "$log" | hasline 'draining: no more episodes' || [ "$(job_state "$job")" != RUNNING ]; }
    wait_for 180 "job $job draining (or requeued) on USR1 near its time limit" drain_or_gone
    release_envs
    # The first start's log ends once the job is pending again; the next start is let go after.
    pending() { [ "$(job_state "$job")" = PENDING ]; }
    wait_for 300 "job $job pending again after its requeue" pending
    offset="$(wc -c <"$log")"
    ctl scontrol update JobId="$job" TimeLimit=60
    ctl scontrol update JobId="$job" StartTime=now
    before="$(cat "$run_dir/stages.jsonl" 2>/dev/null || true)"
    say "requeue: job $job requeued itself near its time limit with episodes $held in flight; $(printf '%s' "$before" | grep -c . || true) of 2 stages before it"
    for e in $held; do
        plain "$log" | hasline "submission episode=$e status=Accepted" \
            || fail "episode $e, in flight at the time limit, was not handed in before the requeue (it runs again): no drain"
    done
    [ "$(printf '%s\n' "$before" | grep -c '"stage"' || true)" = 1 ] || fail "stage 0 did not end before the requeue: stages.jsonl is '$before'"

    # The resumed run: its learner SIGKILLed mid-stage 1 (held, as above), it comes back.
    wait_for 300 "job $job's learner up again after its requeue" up_times 2
    stage1() { after "$log" "$offset" | hasline 'assigned episode='; }
    wait_for 300 "job $job's resumed learner handing out an episode" stage1
    hold_run "$run_dir"
    local killed held_at_kill kill_offset
    held_at_kill="$(after "$log" "$offset" | grep 'assigned episode=' | grep -o 'episode=[0-9]*' | cut -d= -f2 | sort -un | tr '\n' ' ')"
    killed="$(pgrep -u "$USER_NAME" -x autombpo-learne)" || { release_envs; fail "no learner of job $job to kill"; }
    kill_offset="$(wc -c <"$log")"
    kill -KILL "$killed"
    back() {
        [ "$(job_state "$job")" = RUNNING ] || { show_logs "$job" "$run_dir"; fail "job $job is $(job_state "$job") after its learner was killed"; }
        after "$log" "$offset" | hasline "respawn: autombpo-learner exited 137" && [ "$(after "$log" "$offset" | grep -c 'resumed run')" -ge 2 ]
    }
    wait_for 180 "job $job's learner back after SIGKILL (respawned, resumed)" back
    release_envs
    say "requeue: the learner (pid $killed) SIGKILLed in stage 1 came back: $(after "$log" "$offset" | grep -m1 'respawn: ')"
    expect_completed "$job" "$run_dir"
    check_run "$run_dir"
    [ "$(head -c "${#before}" "$run_dir/stages.jsonl")" = "$before" ] || fail "the resumed run's stages.jsonl does not extend the one before the requeue"
    # No episode handed in before the requeue was handed out after it.
    for e in $(head -c "$offset" "$log" | plain | grep 'status=Accepted' | grep -o 'submission episode=[0-9]*' | cut -d= -f2); do
        ! after "$log" "$offset" | hasline "assigned episode=$e " || fail "episode $e, finished before the requeue, ran again after it"
    done
    # The respawned learner left the episodes its workers still ran to them.
    for e in $held_at_kill; do
        ! after "$log" "$kill_offset" | hasline "assigned episode=$e " || fail "episode $e, which its worker still ran, was handed out again after the learner came back"
    done
    [ "$(job_field "$job" Restarts)" = 1 ] || fail "job $job restarted $(job_field "$job" Restarts) times, not once"
    say "requeue: passed (job $job drained at its time limit, requeued and resumed; its learner killed and respawned; all 4 episodes once)"
}

test_join() {
    local run_dir="$WORK/runs/join" job wjob
    with_baseline "$run_dir"
    # One worker slot (amn2) for a stage of two episodes: the other waits for a slot.
    job="$(submit "$run_dir" --nodes=2 --cpus-per-task="$cpus" -w amn1,amn2)"
    training() { plain "$run_dir"/logs/worker-amn2.log 2>/dev/null | grep 'assignment' | hasline 'mode=Train'; }
    wait_for 300 "a training episode in job $job" training
    # Held, that slot keeps its episode until the worker-only job has taken the other.
    hold_run "$run_dir"
    wjob="$(as_user sbatch --parsable --output="$WORK/jobs/job-%j.log" --nodes=1 --cpus-per-task="$cpus" --mem=2G -w amn3 \
        --export="ALL,HOME=$WORK/home,AUTOMBPO_HOME=$ROOT,AUTOMBPO_BIN=$ROOT/target/debug,RUN_DIR=$run_dir,JOIN_TIMEOUT=120,THREADS_PER_SLOT=1,SLOTS_PER_NODE=1,ENV_SERVERS_PER_NODE=1,$SMOKE_MEM" \
        deploy/slurm/worker.sbatch)"
    joined() {
        [[ "$(job_state "$wjob")" =~ ^(PENDING|CONFIGURING|RUNNING)$ ]] || { tail -n 5 "$WORK/jobs/job-$wjob.log"; fail "worker-only job $wjob is $(job_state "$wjob") before it took an episode"; }
        plain "$run_dir/logs/learner.log" | hasline "assigned episode=[0-9]* worker=worker-$wjob-amn3"
    }
    wait_for 300 "worker-only job $wjob taking an episode of job $job" joined
    release_envs
    expect_completed "$job" "$run_dir"
    expect_completed "$wjob" "$run_dir" 120
    check_run "$run_dir"
    plain "$run_dir/logs/worker-$wjob-amn3.log" | hasline 'episode done' || fail "the worker of job $wjob finished no episode"
    say "join: passed (job $wjob on amn3 joined job $job's run from $run_dir/zenoh/join, ran $(plain "$run_dir/logs/worker-$wjob-amn3.log" | grep -c 'episode done') episodes, left when it was over)"
}
