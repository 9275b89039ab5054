#!/usr/bin/env bash
# respawn.sh [--crashes-only] CMD [ARG...]: runs CMD, and again when it exits with an error or is
# killed (a crash, the OOM killer), after a pause that doubles from 1 s to 30 s (back to 1 s after
# a run of a minute or more). It ends when CMD exits 0 (a worker whose run is over) or when this
# script gets SIGTERM or SIGINT (Slurm stopping the step: scancel, requeue, the job's end), which
# it passes on to CMD before waiting for it. With --crashes-only (the learner) only a crash is
# restarted: CMD killed by a signal (status above 128: SIGKILL, the OOM killer, a segfault) or a
# Rust panic (101); any other error (a bad config, a run stopped on a failed episode) would come
# back the same, so it ends the loop with CMD's status.
set -euo pipefail
crashes_only=0
[ "${1:-}" != --crashes-only ] || { crashes_only=1; shift; }
[ "$#" -gt 0 ] || { echo "usage: respawn.sh [--crashes-only] CMD [ARG...]" >&2; exit 2; }
name="$(basename "$1")"
stopping=0
child=""
stop() {
    stopping=1
    [ -z "$child" ] || kill -TERM "$child" 2>/dev/null || true
}
trap stop TERM INT
pause=1
while :; do
    started=$(date +%s)
    "$@" &
    child=$!
    # A trapped signal wakes `wait` early: wait until the child itself has gone.
    while :; do
        wait "$child" && status=0 || status=$?
        kill -0 "$child" 2>/dev/null || break
    done
    child=""
    [ "$stopping" = 0 ] || exit "$status"
    if [ "$status" = 0 ]; then
        echo "respawn: $name exited 0; not restarting"
        exit 0
    fi
    if [ "$crashes_only" = 1 ] && [ "$status" -le 128 ] && [ "$status" != 101 ]; then
        echo "respawn: $name exited $status, not a crash; not restarting"
        exit "$status"
    fi
    [ $(( $(date +%s) - started )) -lt 60 ] || pause=1
    echo "respawn: $name exited $status on $(hostname -s); restarting in ${pause}s"
    sleep "$pause" &
    wait $! || true
    [ "$stopping" = 0 ] || exit "$status"
    pause=$(( pause * 2 > 30 ? 30 : pause * 2 ))
done
