"""Study protocol 3 (docs/study/PROTOCOL-3.md): does the trained controller beat MBPO's schedule
and the best fixed one, on seeds enough to tell? Its summary, table and plots from the per-run
results committed into docs/study/protocol-3/results/ARM/cK.json, written before the first chunk
lands and tested on made-up results (tests/test_protocol3.py).

    python -m autombpo_study.protocol3 docs/study/protocol-3 [--durations FILE]

Writes protocol-3/summary.json, table.md and the plots (paired, finals, curves; .svg and .png);
prints the table and the decision. The statistics are the protocol's (`stats`): the unit of every
test and interval is the evaluation seed (6000-6063; PBT 6000-6015), a pooled arm entering by its
per-seed means. Primary: H1 pooled autombpo − mbpo and H2 pooled autombpo − best-fixed, each the
paired t-test of the per-seed final-return differences, Holm's correction at 0.05 over the two,
with the Wilcoxon signed-rank test and Welch's test on the per-seed means as checks. The ablation
(A1 model trainings, A2 final return, nobonus − autombpo over PPO seeds 1-3, Holm over the two)
and its verdict. Secondary, uncorrected: each controller, RoR (its run chosen by the training
record) and PBT (best member, member 0) against the fixed arms and the pooled one, with auc,
success (McNemar) and model trainings. rliable's IQM and probability of improvement (`robust`) on
the same per-seed values. A phase that has not landed all its runs is described (n, means) and
tested nowhere (the protocol's stopping rule). Each comparison across phases counts its pairs
that ran on one machine (`sharing`). The headline goes under `protocol_3` of docs/study/summary.json.
"""

from __future__ import annotations

import copy
import json
import math
import tomllib
from pathlib import Path

import numpy as np
from scipy import stats as sps

from . import plots, robust
from . import summary as study_summary
from .sharing import on_one_machine, run_machines
from .protocol1 import hyper_rewards
from .results import curves, finite, hours_by_phase, load_results, protocol_commit, read_jsonl, report_main
from .schedules import schedules
from .stats import SUCCESS, clean, describe, fmt, holm, mcnemar, paired, seed_means, t_interval, tests

EVAL_SEEDS = list(range(6000, 6064))
PBT_SEEDS = list(range(6000, 6016))
PPO_SEEDS = [1, 2, 3, 4, 5]
ABLATION_SEEDS = [1, 2, 3]
ROR_RUNS = [1, 2, 3, 4, 5, 6]
FIXED = ("mbpo", "best-fixed")
CONTROLLERS = [f"autombpo-s{s}" for s in PPO_SEEDS]
NOBONUS = [f"nobonus-s{s}" for s in ABLATION_SEEDS]
RORS = [f"ror-r{r}" for r in ROR_RUNS]
# PBT's two results per population, each filed as a run of its seed (see pbt_populations).
PBT_ARMS = ("pbt-best", "pbt-member0")
# The phases whose arms' evaluation runs the report reads (phase A trains and has none), in order.
PHASES = {
    "B": ("primary", [*FIXED, *CONTROLLERS], EVAL_SEEDS),
    "C": ("ablation", NOBONUS, EVAL_SEEDS),
    "D1": ("ror-3", RORS[:3], EVAL_SEEDS),
    "E": ("pbt", ["pbt-best"], PBT_SEEDS),
    "D2": ("ror-6", RORS[3:], EVAL_SEEDS),
}
ALPHA = 0.05
# More seeds than this missing from a primary test and its power is below the plan's.
MISSING_ALLOWED = 6
# The bonus values the evaluation runs are scored with (0.05 × 1450 / 3500 ≈ 0.021: the scaled one).
BONUSES = (0.05, 0.021, 0.0)


def pbt_populations(results: Path) -> tuple[dict[str, dict[int, list[float]]], dict]:
    """Each population (results/pbt/*.json, the format of protocol 1's PBT reports: `members`
    with their per-epoch `returns`, `trajectories` naming each member's MBPO seed) as two runs
    of its seed (member 0's, the other arms' seed): its best member's curve, the member with the
    highest final return (what PBT hands back), and member 0's. A failed member is left out of
    the maximum; a population with no finished member, or a failed member 0, is a failed run."""
    arms: dict[str, dict[int, list[float]]] = {name: {} for name in PBT_ARMS}
    populations = {}
    # By the number in the name (c2 before c10), the populations' order.
    for path in sorted((results / "pbt").glob("*.json"), key=lambda p: (len(p.stem), p.stem)):
        report = json.loads(path.read_text())
        seed_of = {t["member"]: t["seed"] for t in report.get("trajectories", [])}
        members = {m["member"]: m.get("returns") or [] for m in report.get("members", [])}
        seed = seed_of.get(0)
        if seed is None:
            # Without member 0's seed the population cannot be paired with the other arms' seeds.
            populations[path.stem] = {"seed": None, "members": len(members), "note": "member 0's seed not recorded"}
            continue
        done = {m: r for m, r in members.items() if r and finite(r)}
        best = max(done, key=lambda m: (done[m][-1], -m), default=None)
        arms["pbt-best"][seed] = done[best] if best is not None else [float("nan")]
        arms["pbt-member0"][seed] = members.get(0) or [float("nan")]
        populations[path.stem] = {
            "seed": seed, "members": len(members), "failed_members": sorted(set(members) - set(done)),
            "best_member": best, "best_member_seed": seed_of.get(best),
            "best_final": done[best][-1] if best is not None else None,
            "member0_final": done[0][-1] if 0 in done else None,
        }
    return arms, populations


def landed(arms: dict, name: str, seeds: list[int]) -> set[int]:
    """The seeds the arm has a result for, a failed run included (it is never re-run)."""
    return {s for s in arms.get(name, {}) if s in seeds}


def phase_status(arms: dict) -> dict:
    """Per phase: its arms, runs landed against runs planned, and whether it is complete."""
    out = {}
    for key, (name, names, seeds) in PHASES.items():
        n = sum(len(landed(arms, a, seeds)) for a in names)
        planned = len(names) * len(seeds)
        out[key] = {"name": name, "arms": names, "runs_landed": n, "runs_planned": planned,
                    "unit": "population" if key == "E" else "run", "complete": n == planned}
    return out


def ror_training(docs: Path) -> dict:
    """Each RoR run's training record: its stages' mean returns (stages.jsonl) and the statistic
    that picks a run's `best`, the highest stage mean (state.json's best_return where the stages
    are not kept). Run 1 is protocol 1's `train-ror` unless protocol 3 holds a copy."""
    out = {}
    for r in ROR_RUNS:
        kit = docs / f"train-r{r}"
        if r == 1 and not (kit / "state.json").exists():
            kit = docs.parent / "protocol-1" / "train-ror"
        if not (kit / "state.json").exists():
            continue
        state = json.loads((kit / "state.json").read_text())
        stages = [s["mean_return"] for s in read_jsonl(kit / "stages.jsonl")]
        best = max(stages) if stages else state.get("best_return")
        out[f"ror-r{r}"] = {"kit": str(kit), "learner_seed": state.get("seed"), "finished": bool(state.get("finished")),
                            "stage_means": stages, "best_stage_return": best}
    return out


def choose_ror(record: dict, candidates: list[str]) -> str | None:
    """ror-best: the candidate with the highest best-stage mean return in training, ties to the
    lower R (the candidates are in R's order and max keeps the first); never the evaluation."""
    scored = [a for a in candidates if record.get(a, {}).get("best_stage_return") is not None]
    return max(scored, key=lambda a: record[a]["best_stage_return"], default=None)


def confirmatory(a: dict[int, float], b: dict[int, float], planned: int) -> dict:
    """a − b by seed as a confirmatory test: the paired t-test and Wilcoxon (`stats.paired`),
    the 97.5 % interval (Holm's first step) beside the 95 % one, Welch's test on the per-seed
    means as a check, and the seeds missing from the pairs against the plan."""
    out = paired(a, b)
    common = sorted(set(a) & set(b))
    out["ci975"] = t_interval([a[s] - b[s] for s in common], 0.975)
    out["welch_p"] = tests(a, b).get("welch_p")
    out["missing_seeds"] = planned - len(common)
    out["below_planned_power"] = out["missing_seeds"] > MISSING_ALLOWED
    return out


def family(results: dict[str, dict]) -> dict[str, dict]:
    """Holm's correction at ALPHA over a family's paired tests, each given its adjusted p,
    whether it is rejected and the direction of its mean difference where it is."""
    corrected = holm({k: r.get("paired_p") for k, r in results.items()}, ALPHA)
    for k, r in results.items():
        c = corrected[k]
        r.update(holm_threshold=c["threshold"], holm_p=c["adjusted_p"], rejected=c["rejected"],
                 direction=("up" if r["mean_difference"] > 0 else "down") if c["rejected"] else None)
    return results


def interval_text(r: dict) -> str:
    def one(ci):
        return f"[{fmt(ci[0])}, {fmt(ci[1])}]" if ci else "—"
    return (f"mean difference {fmt(r.get('mean_difference'))} over {r.get('n', 0)} seeds, "
            f"95 % CI {one(r.get('ci95'))}, 97.5 % CI {one(r.get('ci975'))}")


def decisions(primary: dict, complete: bool, phase_b: dict) -> list[str]:
    """The write-up's first lines, the protocol's decision rule word for word: a claim only where
    Holm's procedure rejects, otherwise the difference is not shown, with its interval."""
    if not complete:
        return [f"Phase B (primary) is incomplete ({phase_b['runs_landed']} of {phase_b['runs_planned']} runs "
                "landed): protocol 3 makes no claim about AutoMBPO against either fixed schedule."]
    h1, h2 = primary["H1"], primary["H2"]
    lines = []
    # The rule names only the upward claim for H1; a downward rejection is stated as H2's is.
    for name, r, fixed in (("H1", h1, "MBPO's schedule"), ("H2", h2, "the best fixed schedule")):
        if r["direction"] in ("up", "down"):
            ranked = "better than" if r["direction"] == "up" else "below"
            lines.append(f"AutoMBPO schedules MBPO {ranked} {fixed} on this problem ({name}: {interval_text(r)}, "
                         f"Holm-adjusted p {fmt(r['holm_p'], 4)}).")
        else:
            lines.append(f"The difference between AutoMBPO and {fixed} is not shown ({name}: {interval_text(r)}).")
    lines.append("Protocol 1's claim is confirmed." if h1["direction"] == "up" else "Protocol 1's claim is not confirmed.")
    for name, r in (("H1", h1), ("H2", h2)):
        if r["below_planned_power"]:
            lines.append(f"{name} misses {r['missing_seeds']} of {len(EVAL_SEEDS)} seeds (more than {MISSING_ALLOWED}): "
                         "its power is below the plan's.")
    return lines


def ablation_verdict(a1: dict, a2: dict) -> str:
    """The protocol's verdict on the explanation: supported if A1 and A2 are rejected upwards,
    mechanism only if A1 alone is, not supported if A1 is not rejected or is rejected downwards."""
    if a1["direction"] != "up":
        return "not supported"
    return "supported" if a2["direction"] == "up" else "mechanism only"


def compare(x: str, y: str, metric: dict[str, dict], value, seeds: list[int], pooled: set[str]) -> dict:
    """A secondary comparison, uncorrected: final return x − y paired by seed with its 95 %
    interval, Welch's p on the per-seed values, the share of paired seeds where x is above, the
    mean auc and model-training differences by seed, success by McNemar's test where both sides
    are one run a seed (a pooled arm's success is a share per seed, not a paired outcome), and
    rliable's probability of improvement on the per-seed values."""
    a, b = (value(metric["final"], n, seeds) for n in (x, y))
    out = {"x": x, "y": y, "uncorrected": True, **paired(a, b), "welch_p": tests(a, b).get("welch_p")}
    common = sorted(set(a) & set(b))
    out["share_x_above"] = float(np.mean([a[s] > b[s] for s in common])) if common else None
    for key in ("auc", "trainings"):
        d = paired(value(metric[key], x, seeds), value(metric[key], y, seeds))
        out[key] = {k: d.get(k) for k in ("n", "mean_difference", "paired_p")}
    out["success"] = (None if x in pooled or y in pooled else
                      mcnemar(value(metric["success"], x, seeds), value(metric["success"], y, seeds)))
    out["improvement"] = robust.improvement([a[s] for s in common], [b[s] for s in common])
    return out


def not_computed(x: str, y: str, phases_needed: list[str], status: dict) -> dict:
    missing = [f"phase {k} ({status[k]['name']}) incomplete" for k in phases_needed if not status[k]["complete"]]
    return {"x": x, "y": y, "computed": False, "reason": "; ".join(missing)}


def report(docs: Path, durations: Path | None = None, out: Path | None = None, draw: bool = False) -> dict:
    """Protocol 3's summary from the results under `docs`, written (with the table, and the plots
    if `draw`) into `out`, `docs` unless given."""
    out = out or docs
    results = docs / "results"
    arms, chosen = {}, {}
    # Before its first chunk a protocol has no results folder: every arm is missing.
    if results.is_dir():
        arms, chosen = load_results(results)
        # load_results files PBT members under their own seeds; the unit is the population.
        arms.pop("pbt", None)
    pbt_arms, populations = pbt_populations(results) if (results / "pbt").is_dir() else ({n: {} for n in PBT_ARMS}, {})
    arms.update(pbt_arms)
    status = phase_status(arms)
    config = tomllib.loads((docs.parent / "record" / "config.toml").read_text())
    usable = {a: {s: r for s, r in runs.items() if s in EVAL_SEEDS and r["returns"] and finite(r["returns"])}
              for a, runs in chosen.items()}
    sched = schedules({a: r for a, r in usable.items() if r}, config)

    # RoR's arm: r1-r3 once phase D1 is complete, r4-r6 too once D2 is; else descriptive only.
    record = ror_training(docs)
    ror_arm = RORS[:3] + (RORS[3:] if status["D2"]["complete"] else []) if status["D1"]["complete"] else []
    ror_candidates = ror_arm or [a for a in RORS if arms.get(a)]
    ror_best = choose_ror(record, ror_candidates)
    if ror_best:
        arms["ror-best"] = arms[ror_best]
    landed_rors = [a for a in ror_candidates if arms.get(a)]

    # Per arm and seed: final return, auc, success and model trainings of each finished run.
    metric: dict[str, dict[str, dict[int, float]]] = {"final": {}, "auc": {}, "success": {}, "trainings": {}}
    n_epochs = config["mbpo"]["n_epochs"]
    for name, runs in arms.items():
        done = {s: r for s, r in runs.items() if r and finite(r)}
        metric["final"][name] = {s: r[-1] for s, r in done.items()}
        metric["auc"][name] = {s: float(np.mean(r)) for s, r in done.items()}
        metric["success"][name] = {s: r[-1] >= SUCCESS for s, r in done.items()}
        source = ror_best if name == "ror-best" else name
        if source in usable:
            metric["trainings"][name] = {s: float(sum(r["model_trained"])) for s, r in usable[source].items()}
        elif name in FIXED:
            # A fixed arm trains the model the same number of times in every run.
            per_run = sched[name]["model_trainings_per_epoch"] * n_epochs
            metric["trainings"][name] = {s: per_run for s in done}
    pooled = {"autombpo": CONTROLLERS, "nobonus": NOBONUS, "autombpo-s1-s3": CONTROLLERS[:3],
              "ror": ror_arm or landed_rors}
    machines = run_machines(results) if results.is_dir() else {}

    def value(values: dict[str, dict[int, float]], name: str, seeds: list[int]) -> dict[int, float]:
        """An arm's per-seed values on `seeds`: a pooled arm's by the mean over its arms, on the
        seeds every one of them finished."""
        if name in pooled:
            # A pooled arm without arms (RoR before any run landed) has no seed.
            return seed_means(values, pooled[name], seeds) if pooled[name] else {}
        return {s: v for s, v in values.get(name, {}).items() if s in seeds}

    def sharing(x: str, y: str, kind: str, seeds: list[int]) -> dict:
        """How many of the pairs x − y compares (on `kind`) ran on one machine."""
        runs_of = {"ror-best": [ror_best], "pbt-best": ["pbt"], "pbt-member0": ["pbt"]}
        sides = [pooled.get(n) or runs_of.get(n) or [n] for n in (x, y)]
        common = sorted(set(value(metric[kind], x, seeds)) & set(value(metric[kind], y, seeds)))
        return on_one_machine(machines, *sides, common)

    # The descriptive rows: every arm with what it landed, whatever its phase.
    rows = {}
    names = [*FIXED, *CONTROLLERS, "autombpo", *NOBONUS, "nobonus", "autombpo-s1-s3", *RORS, "ror", "ror-best",
             *PBT_ARMS]
    for name in names:
        seeds = PBT_SEEDS if name in PBT_ARMS else EVAL_SEEDS
        finals_ = value(metric["final"], name, seeds)
        if name in pooled:
            row = {"arms": pooled[name], "n_runs": sum(len(metric["final"].get(a, {})) for a in pooled[name]),
                   "n": len(finals_)}
            v = np.array(list(finals_.values()), dtype=float)
            row.update(final_mean=float(v.mean()) if len(v) else None,
                       final_ci95=(float(v.std(ddof=1) * _t(len(v)) / math.sqrt(len(v))) if len(v) > 1 else None),
                       auc_mean=_mean(value(metric["auc"], name, seeds)),
                       success_rate=_mean([x for a in pooled[name] for x in metric["success"].get(a, {}).values()]))
        else:
            row = describe(arms.get(name, {}), seeds)
            row.pop("finals", None)
        row["model_trainings_per_run"] = _mean(value(metric["trainings"], name, seeds)) if name not in PBT_ARMS else None
        row["iqm"] = robust.aggregates(list(finals_.values()))
        rows[name] = row

    complete_b = status["B"]["complete"]
    autombpo = value(metric["final"], "autombpo", EVAL_SEEDS)
    primary: dict = {}
    if complete_b:
        primary = family({
            "H1": {"x": "autombpo", "y": "mbpo",
                   **confirmatory(autombpo, value(metric["final"], "mbpo", EVAL_SEEDS), len(EVAL_SEEDS))},
            "H2": {"x": "autombpo", "y": "best-fixed",
                   **confirmatory(autombpo, value(metric["final"], "best-fixed", EVAL_SEEDS), len(EVAL_SEEDS))},
        })
        for r in primary.values():
            r["improvement"] = robust.improvement(*_common(autombpo, value(metric["final"], r["y"], EVAL_SEEDS)))

    ablation: dict = {"computed": False, "reason": not_computed("", "", ["B", "C"], status)["reason"]}
    if complete_b and status["C"]["complete"]:
        tests_ = family({
            "A1": {"metric": "model trainings per run", "x": "nobonus", "y": "autombpo-s1-s3",
                   **confirmatory(value(metric["trainings"], "nobonus", EVAL_SEEDS),
                                  value(metric["trainings"], "autombpo-s1-s3", EVAL_SEEDS), len(EVAL_SEEDS))},
            "A2": {"metric": "final return", "x": "nobonus", "y": "autombpo-s1-s3",
                   **confirmatory(value(metric["final"], "nobonus", EVAL_SEEDS),
                                  value(metric["final"], "autombpo-s1-s3", EVAL_SEEDS), len(EVAL_SEEDS))},
        })
        # Phase C's runs against phase B's: pairs across phases.
        for key, kind in (("A1", "trainings"), ("A2", "final")):
            tests_[key]["machine_sharing"] = sharing("nobonus", "autombpo-s1-s3", kind, EVAL_SEEDS)
        ablation = {"computed": True, **tests_, "verdict": ablation_verdict(tests_["A1"], tests_["A2"])}

    # Secondary comparisons, uncorrected; each only once every phase it draws on is complete.
    plan = [(c, f, ["B"], EVAL_SEEDS) for c in CONTROLLERS for f in FIXED]
    plan += [("nobonus", f, ["B", "C"], EVAL_SEEDS) for f in FIXED]
    ror_names = ["ror-best", "ror", *(ror_arm or landed_rors)]
    plan += [(r, y, ["B", "D1", *(["D2"] if r in RORS[3:] else [])], EVAL_SEEDS)
             for r in ror_names for y in (*FIXED, "autombpo")]
    plan += [(p, y, ["B", "E"], PBT_SEEDS) for p in PBT_ARMS for y in (*FIXED, "autombpo")]
    secondary = []
    for x, y, needed, seeds in plan:
        # RoR is tested on three runs at least; with fewer it is described, never tested.
        if all(status[k]["complete"] for k in needed) and (x not in ror_names or ror_arm):
            secondary.append({"phases": needed, **compare(x, y, metric, value, seeds, set(pooled))})
            if len(needed) > 1:
                secondary[-1]["machine_sharing"] = sharing(x, y, "final", seeds)
        elif x in ror_names and not ror_arm and all(status[k]["complete"] for k in needed if k != "D1"):
            secondary.append({"x": x, "y": y, "computed": False,
                              "reason": "phase D1 incomplete (fewer than three RoR runs complete): descriptive only"})
        else:
            secondary.append(not_computed(x, y, needed, status))

    # Descriptively and labelled: the RoR run with the highest evaluation mean, chosen on the test seeds.
    eval_means = {a: rows[a]["final_mean"] for a in RORS if rows[a].get("final_mean") is not None}
    ror = {"training": record, "arm": ror_arm, "planned": RORS, "tested": bool(ror_arm), "best": ror_best,
           "best_by": "training record: highest best-stage mean return, ties to the lower R",
           "highest_evaluation_mean": max(eval_means, key=eval_means.get) if eval_means else None,
           "highest_evaluation_mean_note": "selected on the test seeds; descriptive only"}
    if ror_arm and len(ror_arm) < len(RORS):
        ror["note"] = f"tested on {len(ror_arm)} runs; {len(RORS)} were planned"

    summary = {
        "protocol": "docs/study/PROTOCOL-3.md",
        "protocol_commit": protocol_commit(docs, "PROTOCOL-3.md"),
        "unit": "evaluation seed",
        "eval_seeds": EVAL_SEEDS,
        "pbt_seeds": PBT_SEEDS,
        "success_threshold": SUCCESS,
        "phases": status,
        "arms": rows,
        "primary": primary,
        "decision": {"complete": complete_b, "lines": decisions(primary, complete_b, status["B"]),
                     **({k: primary[k]["direction"] for k in primary} if primary else {}),
                     "protocol_1_confirmed": bool(primary) and primary["H1"]["direction"] == "up"},
        "ablation": ablation,
        "ror": ror,
        "pbt": {"populations": populations, "run": bool(populations),
                "result": "best member's final return (a maximum over its members), member 0's beside it"},
        "secondary": secondary,
        "schedules": sched,
        "rliable": {"unit": "evaluation seed", "reps": robust.REPS, "seed": robust.SEED, "ci": robust.CI},
    }
    baseline = docs.parent / "record" / "baseline.json"
    if baseline.exists():
        curve = json.loads(baseline.read_text())["curve"]
        real = {a: r for a, r in arms.items() if a not in (*PBT_ARMS, "ror-best")}
        summary["hyper_rewards"] = {}
        for bonus in BONUSES:
            scored = copy.deepcopy(config)
            scored["hyper"]["model_decision_bonus"] = bonus
            summary["hyper_rewards"][str(bonus)] = hyper_rewards(real, chosen, sched, scored, curve, EVAL_SEEDS)
    if durations and durations.exists():
        summary["hours_by_phase"] = hours_by_phase(durations)
    summary = clean(summary)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2, allow_nan=False) + "\n")
    study_summary.update(out.parent / "summary.json", "protocol_3", headline(summary), config)
    (out / "table.md").write_text(table(summary))
    if draw:
        draw_plots(arms, summary, metric, value, out)
    return summary


# The study summary's part of a test and of an arm's row (docs/study/SUMMARY.md).
TEST_KEYS = ("x", "y", "n", "missing_seeds", "mean_difference", "ci95", "ci975", "paired_t", "paired_p", "holm_p",
             "rejected", "direction")
ARM_KEYS = ("n", "final_mean", "final_ci95", "auc_mean", "success_rate", "model_trainings_per_run")


def headline(summary: dict) -> dict:
    """Protocol 3 in the study summary: its commit, seeds, phases, decision, the primary tests and
    the ablation's, and each arm's row with its IQM."""
    section = {key: summary[key] for key in ("protocol", "protocol_commit", "unit", "eval_seeds", "pbt_seeds",
                                             "success_threshold")}
    section["phases"] = {k: {f: p[f] for f in ("name", "complete", "runs_landed", "runs_planned")}
                         for k, p in summary["phases"].items()}
    section["decision"] = summary["decision"]
    section["primary"] = {k: {f: r.get(f) for f in TEST_KEYS} for k, r in summary["primary"].items()}
    a = summary["ablation"]
    section["ablation"] = ({"computed": True, "verdict": a["verdict"],
                            **{k: {**{f: a[k].get(f) for f in TEST_KEYS}, "machine_sharing": a[k]["machine_sharing"]}
                               for k in ("A1", "A2")}}
                           if a["computed"] else {"computed": False, "reason": a["reason"]})
    section["arms"] = {name: {**{k: row.get(k) for k in ARM_KEYS}, "iqm": row["iqm"].get("iqm"),
                              "iqm_ci95": row["iqm"].get("iqm_ci95")}
                       for name, row in summary["arms"].items()}
    return section


def _t(n: int) -> float:
    return float(sps.t.ppf(0.975, n - 1))


def _mean(values) -> float | None:
    v = list(values.values()) if isinstance(values, dict) else list(values)
    return float(np.mean(v)) if v else None


def _common(a: dict[int, float], b: dict[int, float]) -> tuple[list[float], list[float]]:
    common = sorted(set(a) & set(b))
    return [a[s] for s in common], [b[s] for s in common]


def draw_plots(arms: dict, summary: dict, metric: dict, value, out: Path) -> None:
    diffs = []
    for key, section, kind in (("H1", summary["primary"], "final"), ("H2", summary["primary"], "final"),
                               ("A1", summary["ablation"], "trainings"), ("A2", summary["ablation"], "final")):
        r = section.get(key)
        if not r:
            continue
        a, b = _common(value(metric[kind], r["x"], EVAL_SEEDS), value(metric[kind], r["y"], EVAL_SEEDS))
        diffs.append({"label": f"{key}: {r['x']} − {r['y']}", "differences": np.subtract(a, b),
                      "mean": r.get("mean_difference"), "ci95": r.get("ci95")})
    if diffs:
        plots.paired(diffs, out,
                     xlabel="difference on the same evaluation seed (final-epoch return; A1: model trainings per run)",
                     title="Per-seed differences (dot), mean and 95 % t interval (bar)", unit=" seeds")
    rows = summary["arms"]
    finals_rows = []
    for name, row in rows.items():
        seeds = PBT_SEEDS if name in PBT_ARMS else EVAL_SEEDS
        v = list(value(metric["final"], name, seeds).values())
        if v:
            label = f"{name} (per-seed means)" if "arms" in row else name
            finals_rows.append({"label": label, "values": v, "mean": row.get("final_mean"),
                                "ci95": row.get("final_ci95"), "iqm": row["iqm"].get("iqm")})
    if finals_rows:
        plots.finals(finals_rows, out)
    banded = [("autombpo", CONTROLLERS), ("mbpo", ["mbpo"]), ("best-fixed", ["best-fixed"]),
              ("nobonus", NOBONUS), ("ror-best", ["ror-best"])]
    lines = [{"label": n, "runs": curves(arms, names, EVAL_SEEDS), "band": True} for n, names in banded]
    plots.curves([(f"seeds {EVAL_SEEDS[0]}-{EVAL_SEEDS[-1]} (runs)", lines)], out)


def table(summary: dict) -> str:
    lines = ["### Protocol 3: AutoMBPO against MBPO's schedule and the best fixed one, "
             f"seeds {EVAL_SEEDS[0]}-{EVAL_SEEDS[-1]} (unit: the evaluation seed)", ""]
    lines += summary["decision"]["lines"] + [""]
    lines += ["Phases (a test only where every phase it draws on has landed all its runs):", "",
              "| phase | arms | landed | planned | complete |", "| --- | --- | --- | --- | --- |"]
    for key, p in summary["phases"].items():
        lines.append(f"| {key} ({p['name']}) | {', '.join(p['arms'])} | {p['runs_landed']} | "
                     f"{p['runs_planned']} {p['unit']}s | {'yes' if p['complete'] else 'no (incomplete)'} |")
    lines += ["", "### Arms: n evaluation seeds (a pooled arm: per-seed means; PBT: populations); "
                  "IQM with 95 % stratified-bootstrap interval on the same per-seed values", "",
              "| arm | n (seeds) | runs | final mean ± 95 % CI | success (≥ −300) | mean over epochs | "
              "model trainings per run | IQM [95 % CI] |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name, d in summary["arms"].items():
        i = d.get("iqm") or {}
        iqm = f"{fmt(i.get('iqm'))} [{fmt((i.get('iqm_ci95') or [None])[0])}, {fmt((i.get('iqm_ci95') or [None, None])[1])}]"
        runs = d.get("n_runs", d.get("n", 0))
        lines.append(f"| {name} | {d.get('n', 0)} | {runs} | {fmt(d.get('final_mean'))} ± {fmt(d.get('final_ci95'))} | "
                     f"{fmt(d.get('success_rate'), 2)} | {fmt(d.get('auc_mean'))} | "
                     f"{fmt(d.get('model_trainings_per_run'))} | {iqm} |")
    lines += ["", "### Primary tests (paired t over evaluation seeds, two-sided, Holm at 0.05 over the two)", ""]
    header = ["| test | n (seeds) | missing | mean difference | 95 % CI | 97.5 % CI | t | p | Holm threshold | "
              "Holm p | rejected | Wilcoxon p (check) | Welch p (check) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]

    def test_row(key: str, r: dict) -> str:
        ci = lambda c: f"[{fmt(c[0])}, {fmt(c[1])}]" if c else "—"
        return (f"| {key}: {r['x']} − {r['y']} | {r['n']} | {r['missing_seeds']} | {fmt(r.get('mean_difference'), 2)} | "
                f"{ci(r.get('ci95'))} | {ci(r.get('ci975'))} | {fmt(r.get('paired_t'), 2)} | {fmt(r.get('paired_p'), 4)} | "
                f"{fmt(r['holm_threshold'], 4)} | {fmt(r.get('holm_p'), 4)} | "
                f"{'yes (' + r['direction'] + ')' if r['rejected'] else 'no'} | {fmt(r.get('wilcoxon_p'), 4)} | "
                f"{fmt(r.get('welch_p'), 4)} |")
    if summary["primary"]:
        lines += header + [test_row(k, r) for k, r in summary["primary"].items()]
    else:
        lines.append("Not computed: phase B (primary) is incomplete.")
    a = summary["ablation"]
    lines += ["", "### Ablation: nobonus − autombpo, PPO seeds 1-3 pooled by seed (Holm at 0.05 over A1, A2)", ""]
    if a["computed"]:
        lines += header + [test_row(f"{k} ({a[k]['metric']})", a[k]) for k in ("A1", "A2")]
        lines += ["", f"Verdict on the explanation: **{a['verdict']}**.", "",
                  "Pairs on one machine (phase C's runs against phase B's, on the seed): "
                  + "; ".join(f"{k} {machine_text(a[k]['machine_sharing'])}" for k in ("A1", "A2")) + "."]
    else:
        lines.append(f"Not computed: {a['reason']}.")
    ror = summary["ror"]
    lines += ["", "### RoR: training records (ror-best is chosen by them, not by the evaluation seeds)", "",
              "| run | learner seed | finished | stage means | best-stage mean return | chosen |",
              "| --- | --- | --- | --- | --- | --- |"]
    for name, rec in ror["training"].items():
        lines.append(f"| {name} | {rec['learner_seed']} | {'yes' if rec['finished'] else 'no'} | "
                     f"{' '.join(fmt(x) for x in rec['stage_means'])} | {fmt(rec['best_stage_return'])} | "
                     f"{'ror-best' if name == ror['best'] else ''} |")
    lines += ["", f"RoR arm: {', '.join(ror['arm']) or 'none complete'}"
              + (f" ({ror['note']})" if ror.get("note") else "")
              + ("" if ror["tested"] else "; fewer than three RoR runs landed: descriptive only, no tests")
              + f". Highest evaluation mean (selected on the test seeds, descriptive only): "
              f"{ror['highest_evaluation_mean'] or '—'}."]
    lines += ["", "### Secondary comparisons (uncorrected, not decided on): x − y paired by evaluation seed", "",
              "| x | y | n (seeds) | final: mean difference | 95 % CI | p (paired t) | Welch p | share of seeds x > y | "
              "P(x > y) [95 % CI] | auc difference | model trainings difference | McNemar p (success) | "
              "pairs on one machine |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in summary["secondary"]:
        if c.get("computed") is False:
            lines.append(f"| {c['x']} | {c['y']} | — | not computed: {c['reason']} | | | | | | | | | |")
            continue
        imp = c["improvement"]
        p = (f"{fmt(imp['probability'], 3)} [{fmt(imp['ci95'][0], 3)}, {fmt(imp['ci95'][1], 3)}]"
             if "probability" in imp else "—")
        ci = c.get("ci95")
        lines.append(f"| {c['x']} | {c['y']} | {c['n']} | {fmt(c.get('mean_difference'))} | "
                     f"{'[' + fmt(ci[0]) + ', ' + fmt(ci[1]) + ']' if ci else '—'} | {fmt(c.get('paired_p'), 4)} | "
                     f"{fmt(c.get('welch_p'), 4)} | {fmt(c.get('share_x_above'), 2)} | {p} | "
                     f"{fmt(c['auc'].get('mean_difference'))} | {fmt(c['trainings'].get('mean_difference'), 2)} | "
                     f"{fmt((c.get('success') or {}).get('p'), 4)} | "
                     f"{machine_text(c['machine_sharing']) if 'machine_sharing' in c else '— (one phase)'} |")
    pbt = summary["pbt"]
    lines += ["", "### PBT: one result a population (n = populations, seeds 6000-6015)", ""]
    if not pbt["run"]:
        lines.append("PBT not run (no population has landed).")
    else:
        lines += ["| population | seed | members | failed members | best member (seed: final) | member 0 final |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for name, d in pbt["populations"].items():
            if d["seed"] is None:
                lines.append(f"| {name} | — | {d['members']} | not computable: {d['note']} | | |")
                continue
            lines.append(f"| {name} | {d['seed']} | {d['members']} | {' '.join(map(str, d['failed_members'])) or '—'} | "
                         f"{d['best_member_seed']}: {fmt(d['best_final'])} | {fmt(d['member0_final'])} |")
    rewards = summary.get("hyper_rewards", {})
    if any(rewards.values()):
        lines += ["", "### The hyper-MDP's reward of each arm's runs at each model-decision bonus "
                      "(descriptive; runs, not seeds)", "",
                  "| arm | runs | final mean | " + " | ".join(f"reward, bonus {b}" for b in rewards) + " |",
                  "| --- | --- | --- | " + " | ".join("---" for _ in rewards) + " |"]
        first = next(iter(rewards.values()))
        for name, d in first.items():
            lines.append(f"| {name} | {d['n']} | {fmt(d['final_mean'])} | "
                         + " | ".join(fmt(r.get(name, {}).get("total"), 2) for r in rewards.values()) + " |")
    return "\n".join(lines) + "\n"


def machine_text(shared: dict) -> str:
    unknown = f", {shared['machine_unknown']} with a machine not recorded" if shared["machine_unknown"] else ""
    return f"{shared['one_machine']} of {shared['pairs']}{unknown}"


def main() -> None:
    report_main(report, table, "docs/study/protocol-3")


if __name__ == "__main__":
    main()
