"""Study protocol 2 (docs/study/PROTOCOL-2.md): does acting by argmax at evaluation change what
protocol 1's trained controllers reach? Its summary, table and plots from the per-run results that
`make study` commits into docs/study/protocol-2/results/ARM/cK.json.

    python -m autombpo_study.protocol2 docs/study/protocol-2 [--durations FILE]

Writes protocol-2/summary.json, table.md and the plots (paired, finals, curves, improvement,
profiles, schedules; .svg and .png), and the headline numbers under `protocol_2` of
docs/study/summary.json; prints the table and the decision. The statistics are the protocol's
(`stats`): final-epoch return (primary), mean over epochs, success = final >= -300, model
trainings per run; the primary test is the paired t-test over the evaluation seeds of argmax −
sample, each side a seed's mean over the three PPO seeds, with the Wilcoxon signed-rank test as
its check; beside it each PPO seed's paired test, the pooled arms against the fixed schedules
(protocol 1's tests) and the paired test of the model trainings per run. Beside them rliable's
(`robust`, Agarwal et al., NeurIPS 2021): IQM, mean and median with bootstrap intervals and the
probability of improvement.
"""

from __future__ import annotations

import json
import tomllib
from pathlib import Path

import numpy as np

from . import plots, robust
from . import summary as study_summary
from .protocol1 import PPO_SEEDS, rliable_table
from .results import curves, finals, finite, hours_by_phase, load_results, protocol_commit, report_main
from .schedules import schedules
from .stats import SUCCESS, clean, describe, fmt, paired, per_seed, pooled_row, seed_means, tests

# The protocol's 16 seeds; a smoke check (STUDY_CHECK) runs fewer and reports them as incomplete,
# as protocol 1's report does.
EVAL_SEEDS = list(range(5000, 5016))
ACTINGS = ("sample", "argmax")
FIXED = ("best-fixed", "mbpo")
CONTROLLER_ARMS = [f"{a}-s{s}" for s in PPO_SEEDS for a in ACTINGS]
ARMS = [*CONTROLLER_ARMS, *FIXED]
ALPHA = 0.05


def check_acting(sched: dict[str, dict[int, dict]]) -> None:
    """Refuses a controller run filed under the other acting's arm: the whole comparison rests
    on each result's `acting` being its arm's."""
    for arm, runs in sched.items():
        for seed, run in runs.items():
            acting = run.get("acting")
            if arm.split("-")[0] in ACTINGS and acting is not None and acting != arm.split("-")[0]:
                raise ValueError(f"seed {seed}: acting {acting!r} in arm {arm}")


def rliable_section(arms: dict, rows: dict, seeds: list[int]) -> dict:
    """rliable's aggregates of every row's final returns; the probability of improvement of each
    pooled acting over both fixed schedules, of argmax over sample pooled and per PPO seed."""
    values = {name: curves(arms, row.get("arms") or [name], seeds)[:, -1] for name, row in rows.items()}
    pairs = [(a, f) for a in ACTINGS for f in FIXED] + [("argmax", "sample")]
    pairs += [(f"argmax-s{s}", f"sample-s{s}") for s in PPO_SEEDS]
    return {"unit": "run", "reps": robust.REPS, "seed": robust.SEED, "ci": robust.CI,
            "arms": {name: robust.aggregates(v) for name, v in values.items() if len(v)},
            "improvement": [{"x": x, "y": y, **robust.improvement(values[x], values[y])} for x, y in pairs]}


def report(docs: Path, durations: Path | None, out: Path | None = None, draw: bool = False) -> dict:
    """Protocol 2's summary from the results under `docs`, written (with the table, the plots if
    `draw`, and the study summary one folder up) into `out`, `docs` unless given."""
    out = out or docs
    results = docs / "results"
    arms, sched = {}, {}
    # Before its first chunk a protocol has no results folder: every arm is missing.
    if results.is_dir():
        arms, sched = load_results(results)
        check_acting(sched)
    seeds = EVAL_SEEDS
    # Failed runs are missing from the schedules too.
    usable = {arm: {s: r for s, r in runs.items() if s in seeds and r["returns"] and finite(r["returns"])}
              for arm, runs in sched.items()}
    # Seed -> model trainings (hyper-steps whose action trained the model) of each controller arm.
    runs_trainings = {a: {s: float(sum(r["model_trained"])) for s, r in usable.get(a, {}).items()}
                      for a in CONTROLLER_ARMS}
    fixed = {name: finals(arms, name, seeds) for name in FIXED}
    rows = {}
    for name in ARMS:
        row = describe(arms.get(name, {}), seeds)
        if name in runs_trainings:
            counts = list(runs_trainings[name].values())
            row["model_trainings_per_run"] = float(np.mean(counts)) if counts else None
        mine = finals(arms, name, seeds)
        row["p_vs_mbpo"] = tests(mine, fixed["mbpo"]).get("welch_p") if name != "mbpo" else None
        row["p_vs_best_fixed"] = tests(mine, fixed["best-fixed"]).get("welch_p") if name != "best-fixed" else None
        rows[name] = row
    means, mean_trainings, vs_fixed = {}, {}, {}
    for acting in ACTINGS:
        names = [f"{acting}-s{s}" for s in PPO_SEEDS]
        row = pooled_row(arms, names, seeds)
        counts = [c for a in names for c in runs_trainings[a].values()]
        row["model_trainings_per_run"] = float(np.mean(counts)) if counts else None
        means[acting] = per_seed(arms, names, seeds)
        mean_trainings[acting] = seed_means(runs_trainings, names, seeds)
        # The pooled arms against the fixed ones on the per-seed means, 16 against 16.
        vs_fixed[acting] = {f"vs_{f.replace('-', '_')}": tests(means[acting], fixed[f]) for f in FIXED}
        row["p_vs_mbpo"] = vs_fixed[acting]["vs_mbpo"].get("welch_p")
        row["p_vs_best_fixed"] = vs_fixed[acting]["vs_best_fixed"].get("welch_p")
        rows[acting] = row
    primary = paired(means["argmax"], means["sample"])
    differs = primary.get("paired_p") is not None and primary["paired_p"] < ALPHA
    summary = {
        "protocol": "docs/study/PROTOCOL-2.md",
        "protocol_commit": protocol_commit(docs, "PROTOCOL-2.md"),
        "ppo_seeds": PPO_SEEDS,
        "eval_seeds": seeds,
        "success_threshold": SUCCESS,
        "arms": {name: rows[name] for name in [*CONTROLLER_ARMS, *ACTINGS, *FIXED]},
        "primary": primary,
        "per_ppo_seed": {f"s{s}": paired(finals(arms, f"argmax-s{s}", seeds), finals(arms, f"sample-s{s}", seeds))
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
        summary["hours_by_phase"] = hours_by_phase(durations)
    config = tomllib.loads((docs.parent / "record" / "config.toml").read_text())
    # An arm without a usable run has no schedule.
    summary["schedules"] = schedules({a: r for a, r in usable.items() if r}, config)
    summary["rliable"] = rliable_section(arms, summary["arms"], seeds)
    summary = clean(summary)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    study_summary.update(out.parent / "summary.json", "protocol_2", headline(summary), config)
    (out / "table.md").write_text(table(summary))
    if draw and arms:
        draw_plots(arms, summary, means, out)
    return summary


def headline(summary: dict) -> dict:
    """Protocol 2 in the study summary: its commit, seeds, decision, the primary test, each arm's
    table row with its IQM, and the probabilities of improvement."""
    section = {key: summary[key] for key in ("protocol", "protocol_commit", "ppo_seeds", "eval_seeds",
                                             "success_threshold", "decision", "primary")}
    section["arms"] = study_summary.headline(summary["arms"], summary["rliable"]["arms"], ("model_trainings_per_run",))
    section["improvement"] = summary["rliable"]["improvement"]
    return section


def draw_plots(arms: dict, summary: dict, means: dict, out: Path) -> None:
    seeds, rows, rl = summary["eval_seeds"], summary["arms"], summary["rliable"]["arms"]
    runs = {name: curves(arms, row.get("arms") or [name], seeds) for name, row in rows.items() if row.get("n")}
    diffs = [{"label": "argmax − sample (per-seed means of the 3 PPO seeds)",
              "differences": [means["argmax"][s] - means["sample"][s] for s in sorted(set(means["argmax"]) & set(means["sample"]))],
              "mean": summary["primary"].get("mean_difference"), "ci95": summary["primary"].get("ci95")}]
    for s in PPO_SEEDS:
        a, b = finals(arms, f"argmax-s{s}", seeds), finals(arms, f"sample-s{s}", seeds)
        d = summary["per_ppo_seed"][f"s{s}"]
        diffs.append({"label": f"argmax-s{s} − sample-s{s}", "differences": [a[k] - b[k] for k in sorted(set(a) & set(b))],
                      "mean": d.get("mean_difference"), "ci95": d.get("ci95")})
    plots.paired(diffs, out)
    plots.finals([{"label": name, "values": r[:, -1], "mean": rows[name].get("final_mean"),
                   "ci95": rows[name].get("final_ci95"), "iqm": rl.get(name, {}).get("iqm")}
                  for name, r in runs.items()], out)
    banded = [n for n in (*ACTINGS, *FIXED) if n in runs]
    lines = [{"label": n, "runs": runs[n], "band": True} for n in banded]
    lines += [{"label": n, "runs": runs[n], "ls": "-" if n.startswith("argmax") else ":"}
              for n in CONTROLLER_ARMS if n in runs]
    plots.curves([(f"seeds {seeds[0]}-{seeds[-1]}", lines)], out)
    plots.profiles([("final returns", [{"label": n, "values": runs[n][:, -1]} for n in banded])], out)
    plots.improvement(summary["rliable"]["improvement"], out)
    if len(summary["schedules"]) > 2:
        plots.schedules(summary["schedules"], out)


def table(summary: dict) -> str:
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
    interval = p.get("ci95")
    lines += ["",
              f"Primary test, argmax − sample on the per-seed means of the three PPO seeds, paired t over "
              f"{p['n']} seeds: mean difference {fmt(p.get('mean_difference'))}, 95 % CI "
              f"[{fmt(interval[0] if interval else None)}, {fmt(interval[1] if interval else None)}], "
              f"t {fmt(p.get('paired_t'), 2)}, p {fmt(p.get('paired_p'), 4)}; Wilcoxon p {fmt(p.get('wilcoxon_p'), 4)}. "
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
    lines += rliable_table(summary["rliable"], summary["arms"])
    return "\n".join(lines)


def main() -> None:
    report_main(report, table, "docs/study/protocol-2")


if __name__ == "__main__":
    main()
