#!/usr/bin/env bash
# make study: does AutoMBPO's trained controller schedule MBPO better than MBPO's fixed
# schedule, on the compute-scaled study problem (preset study-pendulum)? Resumable: every phase
# skips what is already done and continues what was interrupted; run it again to go on.
#
#   grid      headroom first: fixed schedules β ∈ {0.05, 0.5} × G ∈ {1, 5, 20} × model training
#             every {τ, 4τ} steps, STUDY_GRID_SEEDS seeds each (seeds 0, 1, ...)
#   baseline  plain MBPO with MBPO's own schedule scaled to the problem (the preset's fixed
#             schedule), on the preset's baseline_runs seeds: the reward baseline
#   train     AutoMBPO: PPO over the preset's hyper-episodes, STUDY_SLOTS at a time (seeds 100+)
#   eval      the `best` controller and the fixed schedule on held-out seeds 1000+
#   report    plots and summary.md of the evaluation (`autombpo-learner report`), the grid table
#
#   STUDY_PHASES      phases to run (default: "grid baseline train eval report")
#   STUDY_PRESET      default study-pendulum
#   STUDY_GRID_SEEDS  default 3
#   STUDY_EVAL_SEEDS  default 16
#   STUDY_SLOTS       hyper-episodes at once (default 2), STUDY_THREADS libtorch threads (default 2)
#
# Results under study-results/ (run dirs and logs; commit only the small summaries). The fixed
# schedules' curves (grid cells and the baseline, a few kB each) are also kept in
# docs/study/record/ beside the resolved config they were run with, and a study on a fresh
# checkout with the same config starts from them instead of running them again.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export LIBTORCH_USE_PYTORCH=1 PATH="$ROOT/.venv/bin:$PATH"
PHASES="${STUDY_PHASES:-grid baseline train eval report}"
PRESET="${STUDY_PRESET:-study-pendulum}"
GRID_SEEDS="${STUDY_GRID_SEEDS:-3}"
EVAL_SEEDS="${STUDY_EVAL_SEEDS:-16}"
SLOTS="${STUDY_SLOTS:-2}"
THREADS="${STUDY_THREADS:-2}"
PORT="${STUDY_PORT:-7471}"
ENDPOINT="tcp/127.0.0.1:$PORT"
OUT="$ROOT/study-results"
BIN="$ROOT/target/release"
mkdir -p "$OUT/logs"

cargo build --release --quiet -p autombpo-learner -p autombpo-worker

source "$ROOT/scripts/procs.sh"
trap 'echo; echo "study: stopped; run it again to continue"; stop_all; exit 130' INT TERM
trap stop_all EXIT

say() { echo "study: $*"; echo "$(date -u +%FT%TZ) $*" >>"$OUT/progress.log"; }

RECORD="$ROOT/docs/study/record"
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
"$BIN/autombpo-learner" config --preset "$PRESET" >"$OUT/config.toml"
mkdir -p "$RECORD"
if [ -f "$RECORD/config.toml" ] && ! cmp -s <(fixed_part "$RECORD/config.toml") <(fixed_part "$OUT/config.toml"); then
    say "docs/study/record/ holds runs of another env or MBPO config: starting a new record"
    rm -f "$RECORD"/*.json
fi
cp "$OUT/config.toml" "$RECORD/config.toml"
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

# One learner run (its arguments) with an env server and a worker, watched by the monitor; its
# wall time is added to durations.tsv (the summary's hours).
phase() {
    local name="$1"; shift
    local started
    started=$(date +%s)
    local_run "$OUT/logs" "$name" "study-$name" --slots "$SLOTS" --threads "$THREADS" -- "$@" || exit 1
    printf '%s\t%s\n' "${name%%-*}" $(( $(date +%s) - started )) >>"$OUT/durations.tsv"
}

# Plain-MBPO runs into DIR (DIR/baseline.json when done), resumed where a run dir exists.
fixed_runs() {
    local name="$1" dir="$2" runs="$3"; shift 3
    if [ -f "$dir/baseline.json" ]; then
        say "$name: done"
        [ -f "$RECORD/$name.json" ] || cp "$dir/baseline.json" "$RECORD/$name.json"
        return
    fi
    local resume=()
    [ -f "$dir/baseline/state.json" ] && resume=(--resume)
    say "$name: $runs run(s) ${resume[*]}"
    phase "$name" baseline --preset "$PRESET" --runs "$runs" --run-dir "$dir" \
        --set mbpo.checkpoint_every=1 "$@" "${resume[@]}"
    cp "$dir/baseline.json" "$RECORD/$name.json"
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
            if [ -f "$OUT/train/state.json" ] && grep -q '"finished": true' "$OUT/train/state.json"; then
                say "train: done"
            elif [ -f "$OUT/train/state.json" ]; then
                say "train: resuming"
                phase train train --resume "$OUT/train"
            else
                say "train: starting"
                phase train train --preset "$PRESET" --run-dir "$OUT/train" --seed 100
            fi
            ;;
        eval)
            if [ -f "$OUT/eval/eval.json" ]; then
                say "eval: done"
            else
                # An interrupted evaluation starts over: its episodes are not checkpointed.
                rm -rf "$OUT/eval"
                seeds="$(seq -s, 1000 $((999 + EVAL_SEEDS)))"
                say "eval: seeds $seeds"
                phase eval eval --preset "$PRESET" --controller "$OUT/train/best" --seeds "$seeds" \
                    --run-dir "$OUT/eval" --baseline "$OUT/train/baseline.json"
            fi
            ;;
        report)
            # The evaluation's report (it finds the training run through the controller), the
            # grid's table and the summary, copied into docs/study/ as the study's record.
            "$BIN/autombpo-learner" report "$OUT/eval" --out "$OUT/report"
            "$BIN/autombpo-learner" report "$OUT/train" --out "$OUT/report-training"
            python3 "$ROOT/scripts/study_grid.py" "$OUT/grid" "$OUT/train/baseline.json" >"$OUT/report/grid.md"
            python3 "$ROOT/scripts/study_summary.py" "$OUT" >"$OUT/report/summary-study.json"
            mkdir -p "$ROOT/docs/study"
            cp "$OUT"/report/*.png "$OUT"/report/*.svg "$OUT/report/grid.md" "$ROOT/docs/study/"
            # Paths in the committed copies are relative to the repository.
            sed "s#$ROOT/##g" "$OUT/report/summary.md" >"$ROOT/docs/study/report.md"
            cp "$OUT/report/summary-study.json" "$ROOT/docs/study/summary.json"
            mkdir -p "$ROOT/docs/study/training"
            cp "$OUT"/report-training/*.png "$OUT"/report-training/*.svg "$ROOT/docs/study/training/"
            sed "s#$ROOT/##g" "$OUT/report-training/summary.md" >"$ROOT/docs/study/training/summary.md"
            say "report: docs/study/ (summary.json, report.md, grid.md, plots)"
            ;;
        *) echo "study: unknown phase $p (grid baseline train eval report)" >&2; exit 1 ;;
    esac
done
