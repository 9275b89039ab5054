# Process helpers shared by the scripts that start a learner, env servers and workers.
# Source it; add every background pid to `pids`.

pids=()

# SIGTERM every started process, then wait for each.
stop_all() {
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
    pids=()
}

# port_open PORT: whether 127.0.0.1:PORT accepts a connection.
port_open() {
    (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null
}

# wait_for_port PORT TRIES MESSAGE [PID]: until 127.0.0.1:PORT accepts, checking every 0.1 s;
# prints MESSAGE and exits after TRIES checks, or at once when process PID has exited.
wait_for_port() {
    for _ in $(seq 1 "$2"); do
        port_open "$1" && return 0
        if [ -n "${4:-}" ] && ! kill -0 "$4" 2>/dev/null; then break; fi
        sleep 0.1
    done
    echo "$3" >&2
    exit 1
}

# local_run LOG_DIR TAG RUN [WORKER_FLAG ...] -- LEARNER_ARG ...: one learner (the Zenoh router
# on $ENDPOINT, port $PORT, binaries in $BIN) running LEARNER_ARGs for run RUN, with one env
# server (from $ROOT/.venv) and one worker (with WORKER_FLAGs) as its clients and the monitor
# in the foreground until the learner exits. Logs: LOG_DIR/{learner,env,worker}-TAG.log.
# ENV_SERVER_FLAGS (word-split) go to the env server, e.g. "--register point=my_envs:PointMass".
# Returns non-zero, after showing the learner's log tail, when the learner fails.
local_run() {
    local logs="$1" tag="$2" run="$3"; shift 3
    local worker_flags=()
    while [ "$#" -gt 0 ] && [ "$1" != "--" ]; do worker_flags+=("$1"); shift; done
    [ "$#" -gt 0 ] && shift
    # A port someone else listens on would pass the wait below and join this run's processes
    # to that router's run.
    if port_open "$PORT"; then
        echo "port $PORT is in use (another learner or router on it?): choose a free one for $run" >&2
        return 1
    fi
    "$BIN/autombpo-learner" "$@" --run "$run" --zenoh-mode router --listen "$ENDPOINT" \
        >>"$logs/learner-$tag.log" 2>&1 &
    local learner=$!
    pids+=("$learner")
    wait_for_port "$PORT" 300 "the learner did not open $ENDPOINT (see $logs/learner-$tag.log)" "$learner"
    # shellcheck disable=SC2086
    "$ROOT/.venv/bin/autombpo-env-server" --connect "$ENDPOINT" --mode client --id "$run-env" ${ENV_SERVER_FLAGS:-} \
        >>"$logs/env-$tag.log" 2>&1 &
    pids+=($!)
    "$BIN/autombpo-worker" --run "$run" --id "$run-worker" --connect "$ENDPOINT" --zenoh-mode client \
        "${worker_flags[@]}" >>"$logs/worker-$tag.log" 2>&1 &
    pids+=($!)
    "$BIN/autombpo-monitor" --run "$run" --connect "$ENDPOINT" --zenoh-mode client --until-learner-exits || true
    if ! wait "$learner"; then
        echo "the learner of $run failed; its log ($logs/learner-$tag.log):" >&2
        tail -n 20 "$logs/learner-$tag.log" >&2
        stop_all
        return 1
    fi
    stop_all
}
