"""Study protocol 1 (docs/study/PROTOCOL.md): its summary, table and plots from the per-run results
that `make study` commits into docs/study/protocol-1/results/ARM/cK.json.

    python -m autombpo_study.protocol1 docs/study/protocol-1 [--durations docs/study/protocol-1/durations.tsv]
    python -m autombpo_study.protocol1 --episodes RUN_DIR KIT/episodes.jsonl  # a training kit's returns

Writes protocol-1/summary.json, table.md and the plots (finals, curves, improvement, profiles,
schedules; .svg and .png), and the headline numbers under `protocol_1` of docs/study/summary.json;
prints the table. The statistics are the protocol's (`stats`): final-epoch return (primary), mean
over epochs, success = final >= -300; Welch's t-test on the pooled arm's per-seed means, the
paired t-test by seed and Mann-Whitney U. Beside them rliable's (`robust`, Agarwal et al.,
NeurIPS 2021): IQM, mean and median with bootstrap intervals and the probability of improvement.
Also: each PPO seed's training, the controllers' schedules against the fixed ones and the
hyper-MDP's reward of each arm (issue 32, item 6), and what PBT did in each population.
"""

from __future__ import annotations

import argparse
import json
import math
import tomllib
from pathlib import Path

import numpy as np

from . import plots, robust
from . import summary as study_summary
from .results import (curves, finals, finite, hours_by_phase, load_results, machines_by_chunk, protocol_commit,
                      training, training_episodes)
from .schedules import schedules
from .stats import SUCCESS, describe, fmt, per_seed, pooled_row, tests

PPO_SEEDS = [1, 2, 3]
EVAL_SEEDS = list(range(3000, 3032))
LONG_SEEDS = list(range(4000, 4016))
POOLED = "autombpo"
HORIZONS = (("arms", "training", EVAL_SEEDS, ""), ("long_horizon", "long", LONG_SEEDS, "long-"))


def pbt_populations(results: Path) -> dict:
    """What PBT did in each population (results/pbt/cK.json): its members' seeds, initial and
    final knobs and final returns, its exploits and explores, and the population's mean final
    return. A population is the independent unit: exploiting copies one member's networks into
    another, so its members' results are not independent runs."""
    populations = {}
    for chunk in sorted((results / "pbt").glob("c*.json")):
        report = json.loads(chunk.read_text())
        seed_of = {t["member"]: t["seed"] for t in report.get("trajectories", [])}
        actions = [e["action"] for e in report.get("events", [])]
        members = []
        for m in report.get("members", []):
            final = m["returns"][-1] if m["returns"] else None
            members.append({"member": m["member"], "seed": seed_of.get(m["member"]), "initial": m["initial"],
                            "final": m["final"], "final_return": final})
        scored = [m for m in members if m["final_return"] is not None and math.isfinite(m["final_return"])]
        finals_ = [m["final_return"] for m in scored]
        best = max(scored, key=lambda m: m["final_return"], default=None)
        populations[chunk.stem] = {
            "members": members,
            "exploits": sum(isinstance(a, dict) and "Exploit" in a for a in actions),
            "explores": sum(a == "Explore" for a in actions),
            "final_mean": float(np.mean(finals_)) if finals_ else None,
            "best_member": None if best is None else {"seed": best["seed"], "final_return": best["final_return"],
                                                      "knobs": best["final"]},
        }
    return {"populations": populations, "population_means": [p["final_mean"] for p in populations.values()]}


def hyper_rewards(arms: dict, chosen: dict[str, dict[int, dict]], sched: dict, config: dict,
                  baseline: list[float], seeds: list[int]) -> dict:
    """What the hyper-MDP's reward (the one PPO maximises) scores each arm's runs on the training
    horizon, split into its two terms: the epochs' (return - baseline[epoch]) / reward_scale and
    the model decisions' bonus (+ for skipping, - for training). A fixed arm is scored as if a
    controller had made its decisions: a hyper-step trains the model where a training falls in it.
    Exploratory (issue 32, item 6): whether the reward ranks the arms as their returns do."""
    hyper = config["hyper"]
    scale, bonus = hyper["reward_scale"], hyper["model_decision_bonus"]
    steps = config["mbpo"]["n_epochs"] * (config["mbpo"]["epoch_length"] // hyper["hyper_step"])
    # The fixed arms' schedules (those without runs of their own) in `schedules`' terms.
    fixed_share = {name: d["model_trained_share"] for name, d in sched.items() if "n" not in d}

    def return_term(returns: list[float]) -> float:
        return sum((r - (baseline[e] if e < len(baseline) else baseline[-1])) / scale for e, r in enumerate(returns))

    out = {}
    for name, runs in arms.items():
        if name.startswith("long-"):
            continue
        terms = []
        for seed, returns in runs.items():
            if seed not in seeds or not (returns and finite(returns)):
                continue
            if name in fixed_share:
                decisions = bonus * steps * (1.0 - 2.0 * fixed_share[name])
            elif seed in chosen.get(name, {}):
                trained = chosen[name][seed]["model_trained"]
                decisions = bonus * (len(trained) - 2.0 * sum(trained))
            else:
                continue
            terms.append((returns[-1], return_term(returns), decisions))
        if terms:
            final, r, d = np.array(terms).T
            out[name] = {"n": len(terms), "final_mean": float(final.mean()), "return_term": float(r.mean()),
                         "decision_term": float(d.mean()), "total": float((r + d).mean())}
    return out


def members(name: str, rows: dict) -> list[str]:
    """The arms whose runs a table row holds: a pooled row's PPO seeds, else the arm itself."""
    return rows[name].get("arms") or [name]


def rliable_section(arms: dict, summary: dict) -> dict:
    """rliable's aggregates of every row's final returns, and the probability of improvement of
    each controller arm (the pooled one and each PPO seed's) over both fixed schedules."""
    out: dict = {"unit": "run", "reps": robust.REPS, "seed": robust.SEED, "ci": robust.CI, "arms": {},
                 "improvement": []}
    for key, _, seeds, prefix in HORIZONS:
        rows = summary[key]
        values = {name: curves(arms, members(name, rows), seeds)[:, -1] for name in rows if rows[name].get("n")}
        out["arms"].update({name: robust.aggregates(v) for name, v in values.items()})
        # Each PPO seed's arm too at the training horizon, where the protocol tests them one by one.
        per_ppo_seed = [] if prefix else [f"{POOLED}-s{s}" for s in PPO_SEEDS]
        controllers = [n for n in (f"{prefix}{POOLED}", *per_ppo_seed) if n in values]
        for x in controllers:
            for y in (f"{prefix}mbpo", f"{prefix}best-fixed"):
                if y in values:
                    out["improvement"].append({"x": x, "y": y, **robust.improvement(values[x], values[y])})
    return out


def report(docs: Path, durations: Path | None, out: Path | None = None, draw: bool = False) -> dict:
    """Protocol 1's summary from the results under `docs`, written (with the table, the plots if
    `draw`, and the study summary one folder up) into `out`, `docs` unless given."""
    out = out or docs
    arms, chosen = load_results(docs / "results")
    # A PPO seed joins the pooled arm once it has runs (its folder appears when its first chunk starts).
    pooled_names = [f"autombpo-s{s}" for s in PPO_SEEDS if arms.get(f"autombpo-s{s}")]
    long_pooled = [f"long-autombpo-s{s}" for s in PPO_SEEDS if arms.get(f"long-autombpo-s{s}")]
    summary = {
        "protocol": "docs/study/PROTOCOL.md",
        "protocol_commit": protocol_commit(docs),
        "ppo_seeds": PPO_SEEDS,
        "eval_seeds": EVAL_SEEDS,
        "long_horizon_seeds": LONG_SEEDS,
        "success_threshold": SUCCESS,
        "arms": {},
        "long_horizon": {},
    }
    for key, horizon, seeds, prefix in HORIZONS:
        pooled = long_pooled if prefix else pooled_names
        mbpo = finals(arms, f"{prefix}mbpo", seeds)
        best_fixed = finals(arms, f"{prefix}best-fixed", seeds)
        # An arm joins the table once it has runs (its folder appears when its first chunk starts).
        names = [a for a in arms if arms[a] and a.startswith(prefix) and (prefix or not a.startswith("long-"))]
        rows = {}
        for name in names:
            d = describe(arms[name], seeds)
            mine = finals(arms, name, seeds)
            d["p_vs_mbpo"] = tests(mine, mbpo).get("welch_p") if name != f"{prefix}mbpo" else None
            d["p_vs_best_fixed"] = tests(mine, best_fixed).get("welch_p") if name != f"{prefix}best-fixed" else None
            rows[name] = d
        if pooled:
            means = per_seed(arms, pooled, seeds)
            row = {**pooled_row(arms, pooled, seeds), "vs_mbpo": tests(means, mbpo),
                   "vs_best_fixed": tests(means, best_fixed)}
            row["p_vs_mbpo"] = row["vs_mbpo"].get("welch_p")
            row["p_vs_best_fixed"] = row["vs_best_fixed"].get("welch_p")
            rows[f"{prefix}{POOLED}"] = row
        summary[key] = rows
        summary[f"{key}_horizon"] = horizon
    primary = summary["arms"].get(POOLED, {}).get("vs_mbpo", {})
    against_best = summary["arms"].get(POOLED, {}).get("vs_best_fixed", {})
    complete = all(summary["arms"].get(a, {}).get("n") == len(EVAL_SEEDS) for a in ["mbpo", "best-fixed", *pooled_names])
    summary["decision"] = {
        "complete": complete and len(pooled_names) == len(PPO_SEEDS),
        "beats_mbpo": bool(primary.get("welch_p") is not None and primary["welch_p"] < 0.05
                           and primary.get("mean_difference", 0) > 0),
        "not_below_best_fixed": bool(against_best.get("welch_p_below") is not None
                                     and against_best["welch_p_below"] >= 0.05),
    }
    if durations and durations.exists():
        summary["hours_by_phase"] = hours_by_phase(durations)
    summary["training"] = training(docs)
    summary["machines"] = machines_by_chunk(docs)
    config = tomllib.loads((docs.parent / "record" / "config.toml").read_text())
    summary["schedules"] = schedules(chosen, config)
    baseline = json.loads((docs.parent / "record" / "baseline.json").read_text())["curve"]
    if (docs / "results" / "pbt").is_dir():
        summary["pbt"] = pbt_populations(docs / "results")
    summary["hyper_rewards"] = hyper_rewards(arms, chosen, summary["schedules"], config, baseline, EVAL_SEEDS)
    summary["rliable"] = rliable_section(arms, summary)
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    study_summary.update(out.parent / "summary.json", "protocol_1", headline(summary), config)
    (out / "table.md").write_text(table(summary))
    if draw and arms:
        draw_plots(arms, summary, out)
    return summary


def headline(summary: dict) -> dict:
    """Protocol 1 in the study summary: its commit, seeds, decision, each arm's table row with
    its IQM, and the probabilities of improvement."""
    section = {key: summary[key] for key in ("protocol", "protocol_commit", "ppo_seeds", "eval_seeds",
                                             "long_horizon_seeds", "success_threshold", "decision")}
    for key in ("arms", "long_horizon"):
        section[key] = study_summary.headline(summary[key], summary["rliable"]["arms"])
    section["improvement"] = summary["rliable"]["improvement"]
    return section


def draw_plots(arms: dict, summary: dict, out: Path) -> None:
    rl = summary["rliable"]["arms"]
    rows = [{"label": name, "values": curves(arms, members(name, summary[key]), seeds)[:, -1],
             "mean": d.get("final_mean"), "ci95": d.get("final_ci95"), "iqm": rl.get(name, {}).get("iqm")}
            for key, _, seeds, _ in HORIZONS for name, d in summary[key].items() if d.get("n")]
    plots.finals(rows, out)
    panels, profile_panels = [], []
    for key, horizon, seeds, prefix in HORIZONS:
        rows = summary[key]
        banded = [n for n in (f"{prefix}{POOLED}", f"{prefix}mbpo", f"{prefix}best-fixed", f"{prefix}ror",
                              f"{prefix}pbt") if n in rows and rows[n].get("n")]
        thin = [n for n in rows if n not in banded and rows[n].get("n")]
        lines = [{"label": n, "runs": curves(arms, members(n, rows), seeds), "band": True} for n in banded]
        lines += [{"label": n, "runs": curves(arms, members(n, rows), seeds),
                   "ls": ":" if n.startswith("untrained") else "-"} for n in thin]
        if not lines:
            continue
        panels.append((f"{horizon} horizon, seeds {seeds[0]}-{seeds[-1]}", lines))
        profile_panels.append((f"{horizon} horizon", [{"label": line["label"], "values": line["runs"][:, -1]}
                                                     for line in lines[:3]]))
    plots.curves(panels, out)
    plots.profiles(profile_panels, out)
    plots.improvement(summary["rliable"]["improvement"], out)
    if len(summary["schedules"]) > 2:
        plots.schedules(summary["schedules"], out)


def ci(values) -> str:
    return f"[{fmt(values[0])}, {fmt(values[1])}]" if values else "—"


def rliable_table(section: dict, rows: dict) -> list[str]:
    """rliable's aggregates a row an arm, in the table's order, and the improvement pairs."""
    lines = [f"### rliable: final return per run, IQM, mean and median with 95 % stratified bootstrap "
             f"intervals ({section['reps']} resamples, seed {section['seed']})", "",
             "| arm | runs | IQM | IQM 95 % CI | mean | mean 95 % CI | median | median 95 % CI |",
             "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in rows:
        a = section["arms"].get(name)
        if a and "iqm" in a:
            lines.append(f"| {name} | {a['n']} | {fmt(a['iqm'])} | {ci(a['iqm_ci95'])} | {fmt(a['mean'])} | "
                         f"{ci(a['mean_ci95'])} | {fmt(a['median'])} | {ci(a['median_ci95'])} |")
    lines += ["", "### rliable: probability of improvement, P(a run of X ends above a run of Y)", "",
              "| X | Y | runs | P(X > Y) | 95 % CI |", "| --- | --- | --- | --- | --- |"]
    for p in section["improvement"]:
        if "probability" in p:
            lines.append(f"| {p['x']} | {p['y']} | {p['n'][0]} against {p['n'][1]} | {fmt(p['probability'], 3)} | "
                         f"[{fmt(p['ci95'][0], 3)}, {fmt(p['ci95'][1], 3)}] |")
    return lines + [""]


def table(summary: dict) -> str:
    lines = []
    for key, title in (("arms", "Training horizon (6 epochs), seeds 3000-3031"),
                       ("long_horizon", "Long horizon (12 epochs), seeds 4000-4015")):
        rows = summary[key]
        if not rows:
            continue
        lines += [f"### {title}", "",
                  "| arm | n | final mean | 95 % CI ± | std | success (≥ −300) | mean over epochs | p vs MBPO | p vs best fixed |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
        for name, d in rows.items():
            lines.append(
                f"| {name} | {d.get('n', 0)} | {fmt(d.get('final_mean'))} | {fmt(d.get('final_ci95'))} | "
                f"{fmt(d.get('final_std'))} | {fmt(d.get('success_rate'), 2)} | {fmt(d.get('auc_mean'))} | "
                f"{fmt(d.get('p_vs_mbpo'), 3)} | {fmt(d.get('p_vs_best_fixed'), 3)} |"
            )
        lines.append("")
    lines += rliable_table(summary["rliable"], {**summary["arms"], **summary["long_horizon"]})
    if summary.get("training"):
        lines += ["### Training runs (PPO seeds)", "",
                  "| run | learner seed | stage | mean over epochs | final-epoch mean | PPO loss | clip fraction |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for name, run in summary["training"].items():
            for st in run["stages"]:
                best = " (best)" if st["stage"] == run["best_stage"] else ""
                lines.append(f"| {name} | {run['learner_seed']} | {st['stage']}{best} | {fmt(st['mean_return'])} | "
                             f"{fmt(st['final_mean'])} | {fmt(st['ppo_loss'], 3)} | {fmt(st['clip_fraction'], 3)} |")
            if not run["finished"]:
                lines.append(f"| {name} | {run['learner_seed']} | (in progress) | | | | |")
        lines.append("")
    sched = summary.get("schedules", {})
    if len(sched) > 2:
        lines += ["### Schedules: model trainings per epoch, mean β and G (evaluation runs)", "",
                  "| arm | n | model trainings per epoch | β per epoch | G per epoch | Spearman ρ (trainings, final) |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for name, d in sched.items():
            if "n" not in d:
                lines.append(f"| {name} (fixed) | — | {fmt(d['model_trainings_per_epoch'])} every epoch | "
                             f"{fmt(d['real_ratio'], 2)} | {d['policy_updates']} | — |")
                continue
            rho = d["spearman_trainings_vs_final"]
            rho_text = "—" if rho is None else f"{rho['rho']:.2f} (p {rho['p']:.3f})"
            lines.append(
                f"| {name} | {d['n']} | {' '.join(fmt(x) for x in d['model_trainings_per_epoch'])} | "
                f"{' '.join(fmt(x, 2) for x in d['real_ratio_per_epoch'])} | "
                f"{' '.join(fmt(x) for x in d['policy_updates_per_epoch'])} | "
                f"{rho_text} |")
        lines.append("")
    pbt = summary.get("pbt", {}).get("populations", {})
    if pbt:
        lines += ["### PBT: each population's exploits, explores, mean final return and best member's knobs "
                  "(β, G, rollout length, real steps between model trainings)", "",
                  "| population | seeds | exploits | explores | mean final | best member (seed: final) | its knobs |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        for name, d in pbt.items():
            seeds = [m["seed"] for m in d["members"] if m["seed"] is not None]
            span = f"{min(seeds)}-{max(seeds)}" if seeds else "—"
            b = d["best_member"]
            best = "—" if b is None else f"{b['seed']}: {fmt(b['final_return'])}"
            k = (b or {}).get("knobs") or {}
            knobs = "—" if not k else (f"{fmt(k['real_ratio'], 2)}, {k['policy_updates']}, {k['rollout_length']}, "
                                       f"{k['model_train_every']}")
            lines.append(f"| {name} | {span} | {d['exploits']} | {d['explores']} | {fmt(d['final_mean'])} | {best} | {knobs} |")
        lines.append("")
    machines = summary.get("machines", {})
    if machines:
        lines += ["### Which machine made each arm's chunks (machines.tsv; docs/study/machines/ID.json)", "",
                  "| arm | chunks by machine |", "| --- | --- |"]
        for name, chunks in machines.items():
            by: dict[str, list[str]] = {}
            for chunk, ident in chunks.items():
                by.setdefault(ident or "not recorded", []).append(chunk)
            groups = [f"{ident}: {' '.join(names)}" for ident, names in by.items()]
            lines.append(f"| {name} | {'; '.join(groups)} |")
        lines.append("")
    rewards = summary.get("hyper_rewards", {})
    if rewards:
        lines += ["### The hyper-MDP's reward of each arm's runs (exploratory; return term + model-decision term)", "",
                  "| arm | n | final mean | return term | model-decision term | reward |",
                  "| --- | --- | --- | --- | --- | --- |"]
        for name, d in sorted(rewards.items(), key=lambda kv: -kv[1]["total"]):
            lines.append(f"| {name} | {d['n']} | {fmt(d['final_mean'])} | {fmt(d['return_term'], 2)} | "
                         f"{fmt(d['decision_term'], 2)} | {fmt(d['total'], 2)} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("docs", nargs="?", type=Path)
    parser.add_argument("--durations", type=Path)
    parser.add_argument("--episodes", nargs=2, type=Path, metavar=("RUN_DIR", "OUT"))
    args = parser.parse_args()
    if args.episodes:
        training_episodes(*args.episodes)
        return
    if args.docs is None:
        parser.error("the protocol's docs folder (docs/study/protocol-1) is needed")
    summary = report(args.docs, args.durations, draw=True)
    print(table(summary))
    print(json.dumps(summary["decision"]))


if __name__ == "__main__":
    main()
