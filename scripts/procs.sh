# Process helpers shared by the scripts that start a learner, env servers and workers.
# Source it; add every background pid to `pids`.

pids=()

# SIGTERM every started process, then wait for each.
stop_all() {
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
    pids=()
}

# wait_for_port PORT TRIES MESSAGE: until 127.0.0.1:PORT accepts, checking every 0.1 s;
# prints MESSAGE and exits after TRIES checks.
wait_for_port() {
    for _ in $(seq 1 "$2"); do
        (exec 3<>"/dev/tcp/127.0.0.1/$1") 2>/dev/null && return 0
        sleep 0.1
    done
    echo "$3" >&2
    exit 1
}
