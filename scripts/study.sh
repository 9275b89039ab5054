#!/usr/bin/env bash
# make study: does AutoMBPO's trained controller schedule MBPO better than MBPO's fixed
# schedule, on the compute-scaled study problem (preset study-pendulum)? It runs the frozen
# protocols docs/study/PROTOCOL.md (protocol 1) and PROTOCOL-2.md (protocol 2: acting by argmax
# at evaluation, an ablation). Resumable: every phase skips what is done and continues what was
# interrupted; run it again to go on. Finished pieces are copied into docs/study/protocol-N/
# (per-run results, the training runs' checkpoints and stage records), so a fresh checkout
# continues from the repository.
#
#   grid      headroom first: fixed schedules β ∈ {0.05, 0.5} × G ∈ {1, 5, 20} × model training
#             every {τ, 4τ} steps, STUDY_GRID_SEEDS seeds each (seeds 0, 1, ...); restored from
#             docs/study/record/
#   baseline  plain MBPO with MBPO's own schedule on the preset's baseline_runs seeds (0-4): the
#             reward baseline; restored from docs/study/record/
#   train     PPO seeds 1-3 (learner seed 10000·S), 100 hyper-episodes each, STUDY_SLOTS at once
#   arms      the fixed schedules and the PPO seeds' controllers on the evaluation seeds
#             3000-3031, in chunks of 8 seeds (the primary test's arms first)
#   ror       RoR trained on the same budget (learner seed 40000), its best on 3000-3031
#   long      the long-horizon arms (12 epochs) on seeds 4000-4015
#   pbt       PBT populations of 8 on seeds 3000-3031
#   p2        protocol 2: protocol 1's trained controllers acting by argmax and by sampling, the
#             best fixed schedule and MBPO's on seeds 5000-5015 (units p2/ARM/cK)
#   report    the protocols' tables, tests and plots (scripts/study_protocol.py,
#             scripts/study_protocol2.py) into docs/study/
#   reeval    make study-eval: the shipped controllers on the protocols' seeds again, compared
#             bit for bit with the committed results (STUDY_REEVAL_ARMS, default protocol 1's
#             autombpo-sS and protocol 2's p2/sample-sS; STUDY_REEVAL_CHUNKS);
#             it fails where the machine that made a result gives other bits. On another machine
#             the bits differ (CPU-dispatched kernels), and it compares the returns instead
#
# Every landed result and training run is tagged with the machine that made it: a line UNIT
# <tab> ID in docs/study/protocol-N/machines.tsv, ID described in docs/study/machines/ID.json
# (scripts/study_reeval.py).
#
#   STUDY_PHASES      phases to run (default: "grid baseline train arms ror long pbt p2 report")
#   STUDY_CHECK=DIR   the whole pipeline at smoke scale into DIR, not the protocol: preset smoke,
#                     8 seeds an arm (one chunk), DIR/study/record and DIR/study/protocol-N in
#                     place of docs/study/ (minutes; a check of this script, its numbers mean
#                     nothing)
#   STUDY_ONLY        only these units of the phases (space-separated patterns over train-s1,
#                     train-ror, baseline, grid-CELL, ARM/cK such as mbpo/c0 or 'autombpo-*/c*',
#                     pbt/cK, p2/ARM/cK); units that share the checkout may run at once on other machines,
#                     on a built checkout (deploy/slurm/study.sbatch runs one unit an array task)
#   STUDY_LIST=1      print the phases' units not yet done, one a line, and run nothing
#   STUDY_PORT        the learner's loopback port (default 7471; a check 7472, reeval 7473)
#   STUDY_SLOTS       hyper-episodes at once (default 2), each on one libtorch thread: a run's
#                     returns are then the same bits on any number of slots (on two threads a
#                     slot's matrix products sum in another order, and the returns drift apart
#                     from the third epoch on: docs/study/protocol-1/RUNS.md)
#
# Results under study-results/ (run dirs and logs; commit only what lands in docs/study/).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export LIBTORCH_USE_PYTORCH=1 PATH="$ROOT/.venv/bin:$PATH"
PHASES="${STUDY_PHASES:-grid baseline train arms ror long pbt p2 report}"
PRESET=study-pendulum
# The protocol's seed counts (chunks of 8).
EVAL_RUNS=32
LONG_RUNS=16
P2_RUNS=16
STUDY="$ROOT/docs/study"
OUT="$ROOT/study-results"
CHECK="${STUDY_CHECK:-}"
if [ -n "$CHECK" ]; then
    PRESET=smoke EVAL_RUNS=8 LONG_RUNS=8 P2_RUNS=8 STUDY="$CHECK/study" OUT="$CHECK/study-results"
    : "${STUDY_PORT:=7472}"   # beside a study on 7471
fi
# make study-eval runs beside a study (7471) and a check (7472).
case " $PHASES " in *" reeval "*) : "${STUDY_PORT:=7473}" ;; esac
GRID_SEEDS="${STUDY_GRID_SEEDS:-3}"
SLOTS="${STUDY_SLOTS:-2}"
PORT="${STUDY_PORT:-7471}"
ENDPOINT="tcp/127.0.0.1:$PORT"
BIN="${STUDY_BIN:-$ROOT/target/release}"   # STUDY_BIN: other binaries (a check's debug build)
mkdir -p "$OUT/logs"
read -ra ONLY <<<"${STUDY_ONLY:-}"
LIST="${STUDY_LIST:-}"
# Whether this is one of several runs of the script that share the checkout (or a listing).
split() { [ "${#ONLY[@]}" -gt 0 ] || [ -n "$LIST" ]; }
# chosen UNIT: whether UNIT is one of STUDY_ONLY's (every unit is without it).
chosen() {
    [ "${#ONLY[@]}" -gt 0 ] || return 0
    local pattern
    for pattern in "${ONLY[@]}"; do
        # shellcheck disable=SC2053
        [[ "$1" == $pattern ]] && return 0
    done
    return 1
}
# pending UNIT (not done): whether to run it now; under STUDY_LIST it is printed instead.
pending() {
    chosen "$1" || return 1
    [ -z "$LIST" ] || { echo "$1"; return 1; }
}

if split || [ -n "${STUDY_BIN:-}" ]; then
    [ -x "$BIN/autombpo-learner" ] && [ -x "$BIN/autombpo-worker" ] ||
        { echo "study: no learner and worker in $BIN (STUDY_ONLY, STUDY_LIST and STUDY_BIN build nothing): cargo build --release first" >&2; exit 1; }
else
    cargo build --release --quiet -p autombpo-learner -p autombpo-worker
fi

source "$ROOT/scripts/procs.sh"
trap 'echo; echo "study: stopped; run it again to continue"; stop_all; exit 130' INT TERM
trap stop_all EXIT

say() { [ -z "$LIST" ] || return 0; echo "study: $*"; echo "$(date -u +%FT%TZ) $*" >>"$OUT/progress.log"; }

RECORD="$STUDY/record"
# Where a recorded curve file lives in study-results/.
recorded_path() {
    case "$1" in
        grid-*) echo "$OUT/grid/${1#grid-}/baseline.json" ;;
        baseline) echo "$OUT/train/baseline.json" ;;
    esac
}
# The fixed schedules' curves depend on the env and the MBPO core only, so the record is reused
# while those sections of the resolved config are unchanged ([hyper], [learner] and [pbt] are
# the controller's).
fixed_part() { awk '/^\[/ { keep = ($1 !~ /^\[(hyper|learner|pbt)/) } keep' "$1"; }
RESOLVED="$(mktemp)"
"$BIN/autombpo-learner" config --preset "$PRESET" >"$RESOLVED"
mkdir -p "$RECORD"
if [ -f "$RECORD/config.toml" ] && ! cmp -s <(fixed_part "$RECORD/config.toml") <(fixed_part "$RESOLVED"); then
    if split; then
        echo "study: $RECORD holds runs of another env or MBPO config: run the study whole once to start a new record" >&2
        exit 1
    fi
    say "docs/study/record/ holds runs of another env or MBPO config: starting a new record"
    rm -f "$RECORD"/*.json
fi
# Renamed into place: runs that share the checkout write the same file at once.
if ! split || [ ! -f "$RECORD/config.toml" ]; then
    cp "$RESOLVED" "$RECORD/.config.toml.$$" && mv "$RECORD/.config.toml.$$" "$RECORD/config.toml"
fi
split || cp "$RESOLVED" "$OUT/config.toml"
# Each slot's run holds its training env and its evaluation envs at once.
EVAL_EPISODES="$(awk -F' *= *' '/^\[/ { s = $0 } s == "[env]" && $1 == "eval_episodes" { print $2 }' "$RESOLVED")"
MACHINE=""
[ -n "$LIST" ] || MACHINE="$(python3 "$ROOT/scripts/study_reeval.py" machine "$STUDY/machines")"
# landed UNIT: tag UNIT's result (or training run) in DOCS with this machine.
landed() { printf '%s\t%s\n' "$1" "$MACHINE" >>"$DOCS/machines.tsv"; }
rm -f "$RESOLVED"
for file in "$RECORD"/*.json; do
    [ -e "$file" ] || continue
    name="$(basename "$file" .json)"
    target="$(recorded_path "$name")"
    if [ -n "$target" ] && [ ! -f "$target" ]; then
        mkdir -p "$(dirname "$target")"
        cp "$file" "$target"
        say "$name: restored from docs/study/record/"
    fi
done

# One learner run (its arguments) with an env server and a worker of PHASE_SLOTS slots (default
# STUDY_SLOTS), one libtorch thread each, watched by the monitor; its wall time is added to
# durations.tsv (the summary's hours). The env server has room for every slot's envs at once
# (beyond its default of 64 for PBT's 8 members, who would otherwise wait forever for the
# members it refused).
phase() {
    local name="$1"; shift
    local started slots="${PHASE_SLOTS:-$SLOTS}"
    local envs=$(( slots * (1 + EVAL_EPISODES) ))
    [ "$envs" -ge 64 ] || envs=64
    started=$(date +%s)
    ENV_SERVER_FLAGS="${ENV_SERVER_FLAGS:-} --max-envs $envs" \
        local_run "$OUT/logs" "$name" "study-$name" --slots "$slots" --threads "$slots" -- "$@" || exit 1
    local line
    line="$(printf '%s\t%s' "$name" $(( $(date +%s) - started )))"
    echo "$line" >>"$OUT/durations.tsv"
    # Protocol 1's costs stay with its results in the repository (a re-evaluation is not one).
    case "$name" in grid-*|baseline|reeval) ;; *) echo "$line" >>"$DOCS/durations.tsv" ;; esac
}

# Plain-MBPO runs into DIR (DIR/baseline.json when done), resumed where a run dir exists.
fixed_runs() {
    local name="$1" dir="$2" runs="$3"; shift 3
    if [ -f "$dir/baseline.json" ]; then
        say "$name: done"
        [ -n "$LIST" ] || [ -f "$RECORD/$name.json" ] || cp "$dir/baseline.json" "$RECORD/$name.json"
        return
    fi
    pending "$name" || return 0
    local resume=()
    [ -f "$dir/baseline/state.json" ] && resume=(--resume)
    say "$name: $runs run(s) ${resume[*]}"
    phase "$name" baseline --preset "$PRESET" --runs "$runs" --run-dir "$dir" \
        --set mbpo.checkpoint_every=1 "$@" "${resume[@]}"
    cp "$dir/baseline.json" "$RECORD/$name.json"
}

# ---- protocol 1 (docs/study/PROTOCOL.md) ----
RUNS="$OUT/p1"   # the protocol's run dirs (DOCS: its folder in the repository)
DOCS="$STUDY/protocol-1"
mkdir -p "$RUNS" "$DOCS/results"
# A check writes its own protocols' config hash: the smoke preset's.
if [ -n "$CHECK" ]; then
    for docs in "$DOCS" "$STUDY/protocol-2"; do
        mkdir -p "$docs"
        "$BIN/autombpo-learner" config --preset "$PRESET" | sha256sum >"$docs/.config.sha256.$$"
        mv "$docs/.config.sha256.$$" "$docs/config.sha256"
    done
fi
BASELINE="$RECORD/baseline.json"

# The protocol (in DOCS) names its preset's resolved config by hash: a different one is another
# study.
protocol_check() {
    local want got
    [ -f "$DOCS/config.sha256" ] ||
        { echo "study: $DOCS/config.sha256 is missing: a protocol names its config by hash" >&2; exit 1; }
    want="$(cut -d' ' -f1 "$DOCS/config.sha256")"
    got="$("$BIN/autombpo-learner" config --preset "$PRESET" | sha256sum | cut -d' ' -f1)"
    if [ "$want" != "$got" ]; then
        echo "study: the resolved $PRESET config ($got) is not $(basename "$DOCS")'s ($want): write a new protocol" >&2
        exit 1
    fi
}

# finished STATE...: whether any of these training runs' state files says it is finished.
finished() { grep -qs '"finished": true' "$@"; }

# seeds FIRST COUNT: "FIRST,FIRST+1,..."
seeds() { seq -s, "$1" $(( $1 + $2 - 1 )); }

# A training run's kit in the repository: what `train --resume` needs, and the returns of every
# finished hyper-episode (episodes.jsonl, for the report).
kit_save() {
    local dir="$1" kit="$2"
    mkdir -p "$kit/checkpoints"
    for f in state.json stages.jsonl config.toml; do
        [ -f "$dir/$f" ] && cp "$dir/$f" "$kit/$f"
    done
    for f in "$dir"/checkpoints/*; do
        [ -f "$f" ] && cp "$f" "$kit/checkpoints/"
    done
    kit_trajectories "$dir" "$kit"
    kit_returns "$dir" "$kit"
}
# Every finished hyper-episode's returns (from the run's CSV records), kept in the kit after its
# trajectory has left it.
kit_returns() {
    python3 "$ROOT/scripts/study_protocol.py" --episodes "$1" "$2/episodes.jsonl"
}
# The finished episodes of the stage in progress (7 KB each), so that a fresh machine resumes
# mid-stage: the learner loads only the complete trajectories planned for its stage. The kit
# drops them once their stage is done, except RoR's: its resumed learner refills its replay
# memory from every earlier stage's trajectories.
kit_trajectories() {
    local dir="$1" kit="$2" stage per first f name episode
    [ -f "$dir/state.json" ] && [ -f "$dir/config.toml" ] || return 0
    stage="$(awk -F': ' '$1 ~ /"stage"/ { gsub(/[^0-9]/, "", $2); print $2 }' "$dir/state.json")"
    per="$(awk -F' = ' '$1 == "episodes_per_stage" { print $2 }' "$dir/config.toml")"
    first=$(( stage * per ))
    grep -q '^algorithm = "ror"' "$dir/config.toml" && first=0
    mkdir -p "$kit/trajectories"
    for f in "$kit"/trajectories/ep*.bin "$dir"/trajectories/ep*.bin; do
        [ -f "$f" ] || continue
        name="$(basename "$f")"
        episode="${name#ep}"
        episode=$(( 10#${episode%%-*} ))
        if [ "$episode" -lt "$first" ]; then
            rm -f "$kit/trajectories/$name"
        elif [ "${f%-incomplete.bin}" = "$f" ] && [ ! -f "$kit/trajectories/$name" ]; then
            cp "$f" "$kit/trajectories/"
        fi
    done
    rmdir "$kit/trajectories" 2>/dev/null || true
}
kit_restore() {
    local dir="$1" kit="$2"
    if [ ! -f "$dir/state.json" ] && [ -f "$kit/state.json" ]; then
        mkdir -p "$dir/checkpoints"
        cp "$kit"/state.json "$kit"/config.toml "$dir/"
        [ -f "$kit/stages.jsonl" ] && cp "$kit/stages.jsonl" "$dir/"
        cp "$kit"/checkpoints/* "$dir/checkpoints/"
        if [ -d "$kit/trajectories" ]; then
            mkdir -p "$dir/trajectories"
            cp "$kit"/trajectories/* "$dir/trajectories/"
        fi
        cp "$BASELINE" "$dir/baseline.json"
        say "$(basename "$kit"): restored from docs/study/protocol-1/"
    fi
}
# While a training run goes on, its kit follows every finished hyper-episode and stage.
kit_follow() {
    local dir="$1" kit="$2" seen="" now
    while sleep 20; do
        now="$(ls "$dir/trajectories" 2>/dev/null | grep -cv -- '-incomplete' || true)"
        if [ -f "$dir/stages.jsonl" ] && ! cmp -s "$dir/stages.jsonl" "$kit/stages.jsonl" 2>/dev/null; then
            kit_save "$dir" "$kit"
            say "$(basename "$kit"): $(wc -l <"$dir/stages.jsonl") stage(s) done, kit in docs/study/protocol-1/"
        elif [ "$now" != "$seen" ]; then
            kit_save "$dir" "$kit"
        fi
        seen="$now"
    done
}

# train_run NAME LEARNER_SEED [--set ...]: one training run of 100 hyper-episodes, resumed.
train_run() {
    local name="$1" seed="$2"; shift 2
    local dir="$RUNS/$name" kit="$DOCS/$name"
    if finished "$dir/state.json" "$kit/state.json"; then
        [ -z "$LIST" ] && chosen "$name" || return 0
    else
        pending "$name" || return 0
    fi
    kit_restore "$dir" "$kit"
    if finished "$dir/state.json"; then
        say "$name: done"
        kit_save "$dir" "$kit"
        return
    fi
    landed "$name"
    kit_follow "$dir" "$kit" &
    local follower=$!
    if [ -f "$dir/state.json" ]; then
        say "$name: resuming"
        phase "$name" train --resume "$dir"
    else
        say "$name: starting (learner seed $seed)"
        mkdir -p "$dir"
        cp "$BASELINE" "$dir/baseline.json"
        phase "$name" train --preset "$PRESET" --run-dir "$dir" --seed "$seed" "$@"
    fi
    kill "$follower" 2>/dev/null || true
    wait "$follower" 2>/dev/null || true
    kit_save "$dir" "$kit"
    say "$name: done"
}

# chunk ARM CHUNK KIND FIRST_SEED [ARGS...]: 8 runs of an arm (KIND fixed: plain MBPO with the
# given --set; KIND controller: the checkpoint in ARGS[0], then eval's options), its result
# copied to DOCS/results/ARM/cCHUNK.json (the protocol's folder; its runs under RUNS). A finished
# chunk in the repository is not run again. The unit is UNIT_PREFIX + ARM/cCHUNK.
UNIT_PREFIX=""
chunk() {
    local arm="$1" k="$2" kind="$3" first="$4"; shift 4
    local result="$DOCS/results/$arm/c$k.json" dir="$RUNS/arms/$arm/c$k"
    if [ -f "$result" ]; then
        say "$UNIT_PREFIX$arm c$k: done"
        return
    fi
    pending "$UNIT_PREFIX$arm/c$k" || return 0
    mkdir -p "$(dirname "$result")"
    case "$kind" in
        fixed)
            local resume=()
            [ -f "$dir/baseline/state.json" ] && resume=(--resume)
            say "$UNIT_PREFIX$arm c$k: seeds $first-$(( first + 7 )) ${resume[*]}"
            phase "${UNIT_PREFIX//\//-}$arm" baseline --preset "$PRESET" --runs 8 --seed "$first" --run-dir "$dir" \
                --set mbpo.checkpoint_every=1 "$@" "${resume[@]}"
            cp "$dir/baseline.json" "$dir/result.json"
            ;;
        controller)
            local controller="$1"; shift
            # An interrupted evaluation starts over: its episodes are not checkpointed.
            rm -rf "$dir"
            say "$UNIT_PREFIX$arm c$k: seeds $first-$(( first + 7 ))"
            phase "${UNIT_PREFIX//\//-}$arm" eval --preset "$PRESET" --controller "$controller" --controller-only \
                --seeds "$(seeds "$first" 8)" --run-dir "$dir" --baseline "$BASELINE" "$@"
            cp "$dir/eval.json" "$dir/result.json"
            ;;
    esac
    cp "$dir/result.json" "$result"
    landed "$arm/c$k"
}

# compared DOCS REEVAL ARM...: the committed and re-evaluated returns of arms another machine
# made, side by side (Welch and paired by seed), into REEVAL/compare.json. An arm named twice
# (two of its chunks made elsewhere) is compared once: the names only select arms.
compared() {
    local docs="$1" out="$2"; shift 2
    say "reeval: $(basename "$docs")'s results made on another machine, compared (Welch and paired by seed; $out/compare.json):"
    python3 "$ROOT/scripts/study_reeval.py" compare "$docs" "$out" "$@"
}

# arm ARM FIRST_SEED N KIND [ARGS...]: N seeds from FIRST_SEED in chunks of 8.
arm() {
    local name="$1" first="$2" n="$3" kind="$4"; shift 4
    for k in $(seq 0 $(( n / 8 - 1 ))); do
        chunk "$name" "$k" "$kind" "$(( first + 8 * k ))" "$@"
    done
}
for p in $PHASES; do
    case "$p" in
        grid)
            for beta in 0.05 0.5; do
                for g in 1 5 20; do
                    for every in 25 100; do
                        cell="b$beta-g$g-m$every"
                        fixed_runs "grid-$cell" "$OUT/grid/$cell" "$GRID_SEEDS" \
                            --set "mbpo.fixed.real_ratio=$beta" --set "mbpo.fixed.policy_updates=$g" \
                            --set "mbpo.fixed_model_train_every=$every"
                    done
                done
            done
            ;;
        baseline)
            fixed_runs baseline "$OUT/train" "$("$BIN/autombpo-learner" config --preset "$PRESET" |
                awk -F' = ' '$1 == "baseline_runs" {print $2}')"
            ;;
        train)
            protocol_check
            for S in 1 2 3; do train_run "train-s$S" $(( 10000 * S )); done
            ;;
        ror)
            protocol_check
            train_run train-ror 40000 --set learner.algorithm=ror
            arm ror 3000 "$EVAL_RUNS" controller "$DOCS/train-ror/checkpoints/best.ot"
            ;;
        arms)
            protocol_check
            arm mbpo 3000 "$EVAL_RUNS" fixed
            arm best-fixed 3000 "$EVAL_RUNS" fixed --set mbpo.fixed_model_train_every=25
            # The primary test's arms first: an unfinished study then reports them.
            for S in 1 2 3; do
                arm "autombpo-s$S" 3000 "$EVAL_RUNS" controller "$DOCS/train-s$S/checkpoints/best.ot"
            done
            for S in 1 2 3; do
                arm "untrained-s$S" 3000 "$EVAL_RUNS" controller "$DOCS/train-s$S/checkpoints/initial.ot"
            done
            ;;
        long)
            protocol_check
            arm long-mbpo 4000 "$LONG_RUNS" fixed --set mbpo.n_epochs=12
            arm long-best-fixed 4000 "$LONG_RUNS" fixed --set mbpo.n_epochs=12 --set mbpo.fixed_model_train_every=25
            for S in 1 2 3; do
                arm "long-autombpo-s$S" 4000 "$LONG_RUNS" controller "$DOCS/train-s$S/checkpoints/best.ot" \
                    --set mbpo.eval_epochs=12
            done
            ;;
        pbt)
            protocol_check
            for k in $(seq 0 $(( EVAL_RUNS / 8 - 1 ))); do
                result="$DOCS/results/pbt/c$k.json" dir="$RUNS/arms/pbt/c$k"
                if [ -f "$result" ]; then say "pbt c$k: done"; continue; fi
                pending "pbt/c$k" || continue
                mkdir -p "$(dirname "$result")"
                # Members wait for each other at every epoch's end: each needs a slot of its own.
                if [ -f "$dir/state.json" ]; then
                    say "pbt c$k: resuming"
                    PHASE_SLOTS=8 phase pbt pbt --resume "$dir"
                else
                    say "pbt c$k: seeds $(( 3000 + 8 * k ))-$(( 3007 + 8 * k ))"
                    PHASE_SLOTS=8 phase pbt pbt --preset "$PRESET" --population 8 --seed $(( 3000 + 8 * k )) \
                        --run-dir "$dir" --set mbpo.checkpoint_every=1
                fi
                cp "$dir/pbt.json" "$result"
                landed "pbt/c$k"
            done
            ;;
        p2)
            # Protocol 2 (docs/study/PROTOCOL-2.md) on protocol 1's finished training runs.
            unfinished=""
            for S in 1 2 3; do
                finished "$DOCS/train-s$S/state.json" || unfinished+=" train-s$S"
            done
            # A listing names the units all the same: on Slurm they run after the training wave.
            if [ -n "$unfinished" ] && [ -z "$LIST" ]; then
                say "p2: waits for protocol 1's training runs ($unfinished )"
                continue
            fi
            P1_DOCS="$DOCS" P1_RUNS="$RUNS"
            DOCS="$STUDY/protocol-2" RUNS="$OUT/p2" UNIT_PREFIX="p2/"
            mkdir -p "$DOCS/results" "$RUNS"
            protocol_check
            for k in $(seq 0 $(( P2_RUNS / 8 - 1 ))); do
                for S in 1 2 3; do
                    best="$P1_DOCS/train-s$S/checkpoints/best.ot"
                    chunk "argmax-s$S" "$k" controller $(( 5000 + 8 * k )) "$best" --act argmax
                    chunk "sample-s$S" "$k" controller $(( 5000 + 8 * k )) "$best" --act sample
                done
            done
            arm best-fixed 5000 "$P2_RUNS" fixed --set mbpo.fixed_model_train_every=25
            arm mbpo 5000 "$P2_RUNS" fixed
            DOCS="$P1_DOCS" RUNS="$P1_RUNS" UNIT_PREFIX=""
            ;;
        report)
            [ -z "$LIST" ] || continue
            python3 "$ROOT/scripts/study_protocol.py" "$DOCS" --durations "$DOCS/durations.tsv"
            say "report: $DOCS (summary.json, table.md, plots)"
            if [ -d "$STUDY/protocol-2/results" ]; then
                python3 "$ROOT/scripts/study_protocol2.py" "$STUDY/protocol-2" \
                    --durations "$STUDY/protocol-2/durations.tsv"
                say "report: $STUDY/protocol-2 (summary.json, table.md)"
            fi
            ;;
        reeval)
            [ -z "$LIST" ] || continue
            protocol_check
            DOCS="$STUDY/protocol-2" protocol_check
            # Per protocol, its arms whose results another machine made (compared, not checked).
            elsewhere_p1="" elsewhere_p2=""
            for name in ${STUDY_REEVAL_ARMS:-autombpo-s1 autombpo-s2 autombpo-s3 p2/sample-s1 p2/sample-s2 p2/sample-s3}; do
                # ARM, or p2/ARM for protocol 2's; a long-horizon arm (long-ARM) runs its
                # controller on its own seeds and epochs, protocol 2's act as the arm's name says.
                docs="$DOCS" out="$OUT/reeval" arm="$name" first=3000 runs="$EVAL_RUNS" extra=()
                case "$name" in
                    p2/*) docs="$STUDY/protocol-2" out="$OUT/reeval/p2" arm="${name#p2/}" first=5000 runs="$P2_RUNS" ;;
                    long-*) first=4000 runs="$LONG_RUNS" extra=(--set mbpo.eval_epochs=12) ;;
                esac
                base="${arm#long-}"
                kind="${base%-*}" checkpoint=best.ot
                case "$kind" in
                    autombpo) ;;
                    untrained) checkpoint=initial.ot ;;
                    argmax|sample) extra+=(--act "$kind") ;;
                    *) echo "study: reeval knows no arm $name (a controller's: autombpo-sS, untrained-sS, long-autombpo-sS, p2/argmax-sS, p2/sample-sS)" >&2; exit 1 ;;
                esac
                ckpt="$DOCS/train-${base##*-}/checkpoints/$checkpoint"
                for k in ${STUDY_REEVAL_CHUNKS:-$(seq 0 $(( runs / 8 - 1 )))}; do
                    committed="$docs/results/$arm/c$k.json" dir="$out/$arm/c$k"
                    [ -f "$committed" ] || { say "reeval $name c$k: no committed result to compare with"; continue; }
                    rm -rf "$dir"
                    phase reeval eval --preset "$PRESET" --controller "$ckpt" --controller-only \
                        --seeds "$(seeds $(( first + 8 * k )) 8)" --run-dir "$dir" --baseline "$BASELINE" "${extra[@]}"
                    if python3 "$ROOT/scripts/study_reeval.py" same "$committed" "$dir/eval.json"; then
                        say "reeval $name c$k: the same returns, bit for bit"
                        continue
                    fi
                    made="$(python3 "$ROOT/scripts/study_reeval.py" made-on "$docs" "$arm/c$k")"
                    if [ "$made" = "$MACHINE" ]; then
                        say "reeval $name c$k: other returns on the machine that made them ($MACHINE): not reproducible"
                        exit 1
                    fi
                    say "reeval $name c$k: other bits: made on ${made:-a machine not recorded}, re-evaluated on $MACHINE"
                    case "$name" in
                        p2/*) elsewhere_p2+=" $arm" ;;
                        *) elsewhere_p1+=" $arm" ;;
                    esac
                done
            done
            # shellcheck disable=SC2086
            [ -z "$elsewhere_p1" ] || compared "$DOCS" "$OUT/reeval" $elsewhere_p1
            # shellcheck disable=SC2086
            [ -z "$elsewhere_p2" ] || compared "$STUDY/protocol-2" "$OUT/reeval/p2" $elsewhere_p2
            ;;
        *) echo "study: unknown phase $p (grid baseline train arms ror long pbt p2 report reeval)" >&2; exit 1 ;;
    esac
done
