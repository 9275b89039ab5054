"""The table, tests and summary of study protocol 2 (docs/study/PROTOCOL-2.md): does acting by
argmax at evaluation change what protocol 1's trained controllers reach? From the per-run results
that `make study` commits into docs/study/protocol-2/results/ARM/cK.json.

    python3 scripts/study_protocol2.py docs/study/protocol-2 [--durations FILE]

Writes docs/study/protocol-2/summary.json and table.md; prints the table and the decision. Every
statistic is the protocol's: final-epoch return (primary), mean over epochs (auc), success =
final >= -300, model trainings per run. The primary test is the paired t-test over the evaluation
seeds of argmax − sample, each side a seed's mean over the three PPO seeds, with the Wilcoxon
signed-rank test as its check; beside it each PPO seed's paired test, the pooled arms against the
fixed schedules (protocol 1's tests), and the paired test of the model trainings per run.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tomllib
from pathlib import Path

import numpy as np
from scipy import stats

sys.path.insert(0, str(Path(__file__).resolve().parent))
import study_protocol as p1  # noqa: E402

PPO_SEEDS = p1.PPO_SEEDS
# The protocol's 16 seeds; a smoke check (STUDY_CHECK) runs fewer and reports them as incomplete,
# as protocol 1's report does.
EVAL_SEEDS = list(range(5000, 5016))
ACTINGS = ("sample", "argmax")
FIXED = ("best-fixed", "mbpo")
CONTROLLER_ARMS = [f"{a}-s{s}" for s in PPO_SEEDS for a in ACTINGS]
ARMS = [*CONTROLLER_ARMS, *FIXED]
ALPHA = 0.05


def clean(value):
    """The summary for JSON: a statistic that is undefined or infinite on constant values (a
    t-test's NaN or ±inf) is null, not an invalid NaN."""
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    if isinstance(value, list):
        return [clean(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def check_acting(sched: dict[str, dict[int, dict]]) -> None:
    """Refuses a controller run filed under the other acting's arm: the whole comparison rests
    on each result's `acting` being its arm's."""
    for arm, runs in sched.items():
        for seed, run in runs.items():
            acting = run.get("acting")
            if arm.split("-")[0] in ACTINGS and acting is not None and acting != arm.split("-")[0]:
                raise ValueError(f"seed {seed}: acting {acting!r} in arm {arm}")


def seed_means(values: dict[str, dict[int, float]], names: list[str], seeds: list[int]) -> dict[int, float]:
    """For each seed all named arms have, the mean of their values (p1.per_seed for any value)."""
    return {s: float(np.mean([values[a][s] for a in names]))
            for s in seeds if all(s in values.get(a, {}) for a in names)}


def paired(a: dict[int, float], b: dict[int, float]) -> dict:
    """a − b on the seeds both have: the mean difference with its 95 % t interval, the paired
    t-test and the Wilcoxon signed-rank test (two-sided)."""
    common = sorted(set(a) & set(b))
    d = np.array([a[s] - b[s] for s in common], dtype=float)
    out = {"n": len(common)}
    if len(d) == 0:
        return out
    out["mean_difference"] = float(d.mean())
    # Equal differences (none at all, when the arms are the same) leave both tests undefined.
    if len(d) < 2 or np.ptp(d) == 0:
        return out | {"ci95": None, "paired_t": None, "paired_p": None, "wilcoxon_p": None}
    half = stats.t.ppf(0.975, len(d) - 1) * d.std(ddof=1) / math.sqrt(len(d))
    t = stats.ttest_rel([a[s] for s in common], [b[s] for s in common])
    return out | {
        "ci95": [float(d.mean() - half), float(d.mean() + half)],
        "paired_t": float(t.statistic),
        "paired_p": float(t.pvalue),
        "wilcoxon_p": float(stats.wilcoxon(d).pvalue),
    }


def report(docs: Path, durations: Path | None) -> dict:
    results = docs / "results"
    arms, sched = {}, {}
    # Before its first chunk a protocol has no results folder: every arm is missing.
    if results.is_dir():
        arms, sched = p1.load_results(results)
        check_acting(sched)
    seeds = EVAL_SEEDS
    # Failed runs are missing from the schedules too.
    usable = {arm: {s: r for s, r in runs.items() if s in seeds and r["returns"] and p1.finite(r["returns"])}
              for arm, runs in sched.items()}
    # Seed -> model trainings (hyper-steps whose action trained the model) of each controller arm.
    runs_trainings = {a: {s: float(sum(r["model_trained"])) for s, r in usable.get(a, {}).items()}
                      for a in CONTROLLER_ARMS}
    fixed = {name: p1.finals(arms, name, seeds) for name in FIXED}
    rows = {}
    for name in ARMS:
        row = p1.describe(arms.get(name, {}), seeds)
        if name in runs_trainings:
            counts = list(runs_trainings[name].values())
            row["model_trainings_per_run"] = float(np.mean(counts)) if counts else None
        mine = p1.finals(arms, name, seeds)
        row["p_vs_mbpo"] = p1.tests(mine, fixed["mbpo"]).get("welch_p") if name != "mbpo" else None
        row["p_vs_best_fixed"] = p1.tests(mine, fixed["best-fixed"]).get("welch_p") if name != "best-fixed" else None
        rows[name] = row
    means, mean_trainings, vs_fixed = {}, {}, {}
    for acting in ACTINGS:
        names = [f"{acting}-s{s}" for s in PPO_SEEDS]
        row = p1.pooled_row(arms, names, seeds)
        counts = [c for a in names for c in runs_trainings[a].values()]
        row["model_trainings_per_run"] = float(np.mean(counts)) if counts else None
        means[acting] = p1.per_seed(arms, names, seeds)
        mean_trainings[acting] = seed_means(runs_trainings, names, seeds)
        # The pooled arms against the fixed ones on the per-seed means, 16 against 16.
        vs_fixed[acting] = {f"vs_{f.replace('-', '_')}": p1.tests(means[acting], fixed[f]) for f in FIXED}
        row["p_vs_mbpo"] = vs_fixed[acting]["vs_mbpo"].get("welch_p")
        row["p_vs_best_fixed"] = vs_fixed[acting]["vs_best_fixed"].get("welch_p")
        rows[acting] = row
    primary = paired(means["argmax"], means["sample"])
    differs = primary.get("paired_p") is not None and primary["paired_p"] < ALPHA
    summary = {
        "protocol": "docs/study/PROTOCOL-2.md",
        "protocol_commit": p1.protocol_commit(docs, "PROTOCOL-2.md"),
        "ppo_seeds": PPO_SEEDS,
        "eval_seeds": seeds,
        "success_threshold": p1.SUCCESS,
        "arms": {name: rows[name] for name in [*CONTROLLER_ARMS, *ACTINGS, *FIXED]},
        "primary": primary,
        "per_ppo_seed": {f"s{s}": paired(p1.finals(arms, f"argmax-s{s}", seeds), p1.finals(arms, f"sample-s{s}", seeds))
                         for s in PPO_SEEDS},
        "vs_fixed": vs_fixed,
        "model_trainings": paired(mean_trainings["argmax"], mean_trainings["sample"]),
        "decision": {
            # Every run has a result; a failed one is counted as missing, never re-run.
            "complete": all(not rows[name]["missing"] for name in ARMS),
            "argmax_differs": differs,
            "direction": ("higher" if primary["mean_difference"] > 0 else "lower") if differs else None,
        },
    }
    if durations and durations.exists():
        summary["hours_by_phase"] = p1.hours_by_phase(durations)
    config = tomllib.loads((docs.parent / "record" / "config.toml").read_text())
    # An arm without a usable run has no schedule.
    summary["schedules"] = p1.schedules({a: r for a, r in usable.items() if r}, config)
    summary = clean(summary)
    (docs / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    (docs / "table.md").write_text(table(summary))
    return summary


def table(summary: dict) -> str:
    fmt = p1.fmt
    lines = [f"### Protocol 2: argmax against sampled actions, seeds {summary['eval_seeds'][0]}-{summary['eval_seeds'][-1]}",
             "",
             "| arm | n | final mean ± 95 % CI | success (≥ −300) | mean over epochs | model trainings per run | p vs MBPO | p vs best fixed |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, d in summary["arms"].items():
        lines.append(
            f"| {name} | {d.get('n', 0)} | {fmt(d.get('final_mean'))} ± {fmt(d.get('final_ci95'))} | "
            f"{fmt(d.get('success_rate'), 2)} | {fmt(d.get('auc_mean'))} | {fmt(d.get('model_trainings_per_run'))} | "
            f"{fmt(d.get('p_vs_mbpo'), 3)} | {fmt(d.get('p_vs_best_fixed'), 3)} |")
    p, decision = summary["primary"], summary["decision"]
    ci = p.get("ci95")
    lines += ["",
              f"Primary test, argmax − sample on the per-seed means of the three PPO seeds, paired t over "
              f"{p['n']} seeds: mean difference {fmt(p.get('mean_difference'))}, 95 % CI "
              f"[{fmt(ci[0] if ci else None)}, {fmt(ci[1] if ci else None)}], t {fmt(p.get('paired_t'), 2)}, "
              f"p {fmt(p.get('paired_p'), 4)}; Wilcoxon p {fmt(p.get('wilcoxon_p'), 4)}. "
              + (f"Argmax changes the final return ({decision['direction']})." if decision["argmax_differs"]
                 else "Too few seeds with both pooled arms for a test." if p["n"] < 2
                 else "The data do not show a difference.")
              + ("" if decision["complete"] else " (Protocol incomplete.)"),
              "",
              "Per PPO seed, argmax-sS − sample-sS, paired t:"]
    for s, d in summary["per_ppo_seed"].items():
        lines.append(f"- {s}: n {d['n']}, mean difference {fmt(d.get('mean_difference'))}, p {fmt(d.get('paired_p'), 4)}")
    m = summary["model_trainings"]
    lines += ["", f"Model trainings per run, argmax − sample on the per-seed means, paired t over {m['n']} seeds: "
                  f"mean difference {fmt(m.get('mean_difference'), 2)}, p {fmt(m.get('paired_p'), 4)}.", ""]
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("docs", type=Path, help="the protocol's folder (docs/study/protocol-2)")
    parser.add_argument("--durations", type=Path)
    args = parser.parse_args()
    summary = report(args.docs, args.durations)
    print(table(summary))
    print(json.dumps(summary["decision"]))


if __name__ == "__main__":
    main()
