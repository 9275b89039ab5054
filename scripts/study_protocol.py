"""The table, tests and summary of study protocol 1 (docs/study/PROTOCOL.md) from the per-run
results that `make study` commits into docs/study/protocol-1/results/ARM/cK.json.

    python3 scripts/study_protocol.py docs/study/protocol-1 [--durations study-results/durations.tsv]
    python3 scripts/study_protocol.py --episodes RUN_DIR KIT/episodes.jsonl  # a training kit's returns

Writes docs/study/protocol-1/summary.json, table.md, finals.svg and schedules.svg, and the
headline numbers into docs/study/summary.json beside its earlier keys; prints the table. Every statistic is the protocol's: final-epoch return (primary), mean over epochs (auc),
success = final >= -300; Welch's t-test on the pooled arm's per-seed means, the paired t-test by
seed and Mann-Whitney U. Beside them: each PPO seed's training (stage means, best stage, final-
epoch mean per stage), the controllers' schedules against the fixed ones (issue 32, item 6) and
what PBT did in each population (exploits, explores, its best member's knobs).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
from scipy import stats

SUCCESS = -300.0
PPO_SEEDS = [1, 2, 3]
EVAL_SEEDS = list(range(3000, 3032))
LONG_SEEDS = list(range(4000, 4016))
POOLED = "autombpo"
# The protocol's best fixed schedule trains the model every 25 real steps (MBPO's: the preset's).
BEST_FIXED_MODEL_EVERY = 25


def runs_of(result: dict) -> dict[int, list[float]]:
    """Seed -> per-epoch returns of one chunk file (a baseline, an eval or a PBT result)."""
    if "controller_runs" in result:
        return {r["seed"]: r["returns"] for r in result["controller_runs"]}
    if "trajectories" in result:
        return {t["seed"]: t["returns"] for t in result["trajectories"]}
    seeds = result.get("seeds") or []
    if len(seeds) != len(result["runs"]):
        raise ValueError("a baseline result without its seeds")
    return dict(zip(seeds, result["runs"]))


def load_results(results: Path) -> tuple[dict[str, dict[int, list[float]]], dict[str, dict[int, dict]]]:
    """Each chunk file read once: arm -> seed -> per-epoch returns, and arm -> seed -> the
    per-hyper-step schedule a controller chose and how it acted (evaluation results only)."""
    arms: dict[str, dict[int, list[float]]] = {}
    chosen: dict[str, dict[int, dict]] = {}
    for arm_dir in sorted(p for p in results.iterdir() if p.is_dir()):
        runs: dict[int, list[float]] = {}
        for chunk in sorted(arm_dir.glob("c*.json")):
            result = json.loads(chunk.read_text())
            runs.update(runs_of(result))
            for run in result.get("controller_runs", []):
                if run.get("schedule"):
                    chosen.setdefault(arm_dir.name, {})[run["seed"]] = {
                        **run["schedule"], "returns": run["returns"], "acting": result.get("acting")}
        arms[arm_dir.name] = runs
    return arms, chosen


def finite(values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def describe(runs: dict[int, list[float]], seeds: list[int]) -> dict:
    done = {s: r for s, r in runs.items() if s in seeds and r and finite(r)}
    failed = sorted(s for s, r in runs.items() if s in seeds and not (r and finite(r)))
    finals = np.array([done[s][-1] for s in sorted(done)], dtype=float)
    aucs = np.array([float(np.mean(done[s])) for s in sorted(done)], dtype=float)
    n = len(finals)
    out = {"n": n, "missing": sorted(set(seeds) - set(done) - set(failed)), "failed": failed}
    if n == 0:
        return out
    std = float(finals.std(ddof=1)) if n > 1 else 0.0
    half = float(stats.t.ppf(0.975, n - 1) * std / math.sqrt(n)) if n > 1 else float("nan")
    out.update(
        final_mean=float(finals.mean()),
        final_std=std,
        final_ci95=half,
        auc_mean=float(aucs.mean()),
        success_rate=float(np.mean(finals >= SUCCESS)),
        finals={str(s): done[s][-1] for s in sorted(done)},
    )
    return out


def per_seed(arms: dict, names: list[str], seeds: list[int]) -> dict[int, float]:
    """For each seed every named arm ran, the mean of their final returns."""
    out = {}
    for s in seeds:
        values = [arms[a][s][-1] for a in names if s in arms.get(a, {}) and finite(arms[a][s])]
        if len(values) == len(names):
            out[s] = float(np.mean(values))
    return out


def pooled_row(arms: dict, names: list[str], seeds: list[int]) -> dict:
    """The named arms' runs on `seeds` described together, and their per-seed means (a seed
    counts where every named arm ran it)."""
    flat = [arms[a][s] for a in names for s in seeds if s in arms.get(a, {}) and arms[a][s] and finite(arms[a][s])]
    finals_all = np.array([r[-1] for r in flat], dtype=float)
    means = per_seed(arms, names, seeds)
    n = len(finals_all)
    std = float(finals_all.std(ddof=1)) if n > 1 else 0.0
    return {
        "n": n,
        "n_seeds": len(means),
        "final_mean": float(finals_all.mean()) if n else None,
        "final_std": std,
        "final_ci95": float(stats.t.ppf(0.975, n - 1) * std / math.sqrt(n)) if n > 1 else None,
        "auc_mean": float(np.mean([np.mean(r) for r in flat])) if n else None,
        "success_rate": float(np.mean(finals_all >= SUCCESS)) if n else None,
        "arms": names,
        "per_seed_means": {str(s): v for s, v in means.items()},
    }


def tests(a: dict[int, float], b: dict[int, float]) -> dict:
    """Welch (two-sided, and one-sided for a < b), paired t by seed, Mann-Whitney U."""
    xa, xb = np.array(list(a.values())), np.array(list(b.values()))
    if len(xa) < 2 or len(xb) < 2:
        return {"n": [len(xa), len(xb)]}
    welch = stats.ttest_ind(xa, xb, equal_var=False)
    below = stats.ttest_ind(xa, xb, equal_var=False, alternative="less")
    common = sorted(set(a) & set(b))
    paired = stats.ttest_rel([a[s] for s in common], [b[s] for s in common]) if len(common) > 1 else None
    mw = stats.mannwhitneyu(xa, xb, alternative="two-sided")
    return {
        "n": [len(xa), len(xb)],
        "mean_difference": float(xa.mean() - xb.mean()),
        "welch_t": float(welch.statistic),
        "welch_p": float(welch.pvalue),
        "welch_p_below": float(below.pvalue),
        "paired_n": len(common),
        "paired_p": float(paired.pvalue) if paired is not None else None,
        "mann_whitney_p": float(mw.pvalue),
    }


def finals(arms: dict, name: str, seeds: list[int]) -> dict[int, float]:
    return {s: r[-1] for s, r in arms.get(name, {}).items() if s in seeds and r and finite(r)}


TRAJECTORY_FILE = re.compile(r"^ep(\d{6})-([0-9a-f]{16})\.bin$")


def csv_returns(path: Path, attempt: int) -> list[float]:
    """Per-epoch evaluation returns of one attempt in a hyper-episode's CSV record."""
    if not path.exists():
        return []
    by_epoch = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if row.get("attempt") == str(attempt) and row.get("charts/eval_return"):
                by_epoch[int(row["epoch"])] = float(row["charts/eval_return"])
    return [by_epoch[e] for e in sorted(by_epoch)]


def training_episodes(run_dir: Path, out: Path) -> int:
    """Adds to OUT (JSON lines) the per-epoch returns of every complete hyper-episode of a
    training run dir that OUT lacks, from the CSV rows of the attempt that counted (the one its
    trajectory file names). A training kit keeps them, since it drops the trajectories of finished
    stages. Returns the number of episodes OUT holds."""
    known: dict[int, dict] = {}
    if out.exists():
        for line in out.read_text().splitlines():
            record = json.loads(line)
            known[record["episode"]] = record
    n_epochs = tomllib.loads((run_dir / "config.toml").read_text())["mbpo"]["n_epochs"]
    for path in sorted((run_dir / "trajectories").glob("ep*.bin")):
        match = TRAJECTORY_FILE.match(path.name)
        if not match or int(match[1]) in known:
            continue
        episode, attempt = int(match[1]), int(match[2], 16)
        returns = csv_returns(run_dir / "csv" / f"train-episode-{episode:04}.csv", attempt)
        if len(returns) == n_epochs:
            known[episode] = {"episode": episode, "attempt": attempt, "returns": returns}
    out.write_text("".join(json.dumps(known[e]) + "\n" for e in sorted(known)))
    return len(known)


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def training(docs: Path) -> dict:
    """Per training kit: its learner seed, the stage means (mean over a stage's hyper-episodes of
    their mean return over epochs, what `best` is chosen on), the final-epoch mean of each stage
    where the kit holds all its episodes' returns, and the best stage."""
    out = {}
    for kit in sorted(p for p in docs.glob("train-*") if (p / "state.json").exists()):
        state = json.loads((kit / "state.json").read_text())
        episodes = {r["episode"]: r["returns"] for r in read_jsonl(kit / "episodes.jsonl")}
        stages = []
        for record in read_jsonl(kit / "stages.jsonl"):
            finals_ = [episodes[e][-1] for e in record["episodes"] if e in episodes]
            stages.append({
                "stage": record["stage"],
                "episodes": len(record["episodes"]),
                "mean_return": record["mean_return"],
                "final_mean": float(np.mean(finals_)) if len(finals_) == len(record["episodes"]) else None,
                "ppo_loss": record.get("ppo_loss"),
                "clip_fraction": record.get("clip_fraction"),
            })
        out[kit.name] = {
            "learner_seed": state.get("seed"),
            "finished": bool(state.get("finished")),
            "best_stage": state.get("best_stage"),
            "best_return": state.get("best_return"),
            "stages": stages,
        }
    return out


def fixed_schedule(config: dict, every: int) -> dict:
    """A fixed arm's schedule in the controllers' terms: hyper-steps a model training falls in."""
    mbpo, hyper = config["mbpo"], config["hyper"]
    per_epoch = mbpo["epoch_length"] // hyper["hyper_step"]
    return {
        "model_trainings_per_epoch": mbpo["epoch_length"] / every,
        "model_trained_share": min(1.0, hyper["hyper_step"] / every),
        "hyper_steps_per_epoch": per_epoch,
        "real_ratio": mbpo["fixed"]["real_ratio"],
        "policy_updates": mbpo["fixed"]["policy_updates"],
    }


def schedules(per_arm: dict[str, dict[int, dict]], config: dict) -> dict:
    """Per controller arm: the share of runs training the model at each hyper-step, model
    trainings per epoch, mean β and G per epoch, and whether a run's model trainings go with
    its final return (Spearman over the arm's runs); beside them the fixed arms' schedules."""
    per_epoch = config["mbpo"]["epoch_length"] // config["hyper"]["hyper_step"]
    out = {
        "mbpo": fixed_schedule(config, config["mbpo"]["fixed_model_train_every"]),
        "best-fixed": fixed_schedule(config, BEST_FIXED_MODEL_EVERY),
    }
    for arm, runs in per_arm.items():
        trained = np.array([r["model_trained"] for r in runs.values()], dtype=float)
        beta = np.array([r["real_ratio"] for r in runs.values()], dtype=float)
        updates = np.array([r["policy_updates"] for r in runs.values()], dtype=float)
        epochs = trained.shape[1] // per_epoch
        by_epoch = lambda x: x[:, : epochs * per_epoch].reshape(len(x), epochs, per_epoch)
        totals = trained.sum(axis=1)
        final = np.array([r["returns"][-1] for r in runs.values()], dtype=float)
        rho = stats.spearmanr(totals, final) if len(runs) > 2 and totals.std() > 0 else None
        out[arm] = {
            "n": len(runs),
            "hyper_steps_per_epoch": per_epoch,
            "model_trained_share": trained.mean(axis=0).tolist(),
            "model_trainings_per_epoch": by_epoch(trained).sum(axis=2).mean(axis=0).tolist(),
            "model_trainings_per_run": float(totals.mean()),
            "real_ratio_per_epoch": by_epoch(beta).mean(axis=(0, 2)).tolist(),
            "policy_updates_per_epoch": by_epoch(updates).mean(axis=(0, 2)).tolist(),
            "spearman_trainings_vs_final": None if rho is None else
                {"rho": float(rho.statistic), "p": float(rho.pvalue)},
        }
    return out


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
        finals = [m["final_return"] for m in scored]
        best = max(scored, key=lambda m: m["final_return"], default=None)
        populations[chunk.stem] = {
            "members": members,
            "exploits": sum(isinstance(a, dict) and "Exploit" in a for a in actions),
            "explores": sum(a == "Explore" for a in actions),
            "final_mean": float(np.mean(finals)) if finals else None,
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


def protocol_commit(docs: Path, name: str = "PROTOCOL.md") -> str | None:
    """The commit that added the protocol file `name` beside the protocol's folder `docs`."""
    protocol = (docs.parent / name).resolve()
    try:
        out = subprocess.run(
            ["git", "log", "--diff-filter=A", "--format=%H", "--", str(protocol)],
            capture_output=True, text=True, check=True, cwd=protocol.parent,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    commits = out.stdout.split()
    return commits[-1] if commits else None


def hours_by_phase(durations: Path) -> dict[str, float]:
    """Lines "name<TAB>seconds" summed by name, in hours."""
    seconds: dict[str, int] = {}
    for line in durations.read_text().splitlines():
        name, secs = line.split("\t")
        seconds[name] = seconds.get(name, 0) + int(secs)
    return {k: round(v / 3600, 3) for k, v in sorted(seconds.items())}


def machine_tags(docs: Path) -> dict[str, str]:
    """Unit -> the machine that made its result (DOCS/machines.tsv; a unit's last line counts)."""
    path = docs / "machines.tsv"
    tags = {}
    if path.exists():
        for line in path.read_text().splitlines():
            unit, _, ident = line.partition("\t")
            tags[unit] = ident
    return tags


def machines_by_chunk(docs: Path) -> dict[str, dict[str, str | None]]:
    """Arm -> chunk -> the machine that made it (None where none was recorded)."""
    tags = machine_tags(docs)
    out: dict[str, dict[str, str | None]] = {}
    for chunk in sorted((docs / "results").glob("*/c*.json")):
        out.setdefault(chunk.parent.name, {})[chunk.stem] = tags.get(f"{chunk.parent.name}/{chunk.stem}")
    return out


def fmt(x, digits=1) -> str:
    return "—" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{digits}f}"


def report(docs: Path, durations: Path | None) -> dict:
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
    for horizon, seeds, key, pooled, prefix in (
        ("training", EVAL_SEEDS, "arms", pooled_names, ""),
        ("long", LONG_SEEDS, "long_horizon", long_pooled, "long-"),
    ):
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
            rows[f"{prefix}{POOLED}"] = {
                **pooled_row(arms, pooled, seeds),
                "vs_mbpo": tests(means, mbpo),
                "vs_best_fixed": tests(means, best_fixed),
            }
            rows[f"{prefix}{POOLED}"]["p_vs_mbpo"] = rows[f"{prefix}{POOLED}"]["vs_mbpo"].get("welch_p")
            rows[f"{prefix}{POOLED}"]["p_vs_best_fixed"] = rows[f"{prefix}{POOLED}"]["vs_best_fixed"].get("welch_p")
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
    (docs / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    merge_into_study_summary(docs.parent / "summary.json", summary)
    (docs / "table.md").write_text(table(summary))
    if arms:
        (docs / "finals.svg").write_text(finals_svg(arms, summary))
    if len(summary["schedules"]) > 2:
        (docs / "schedules.svg").write_text(schedules_svg(summary["schedules"]))
    return summary


ARM_KEYS = ("n", "final_mean", "final_ci95", "auc_mean", "success_rate", "p_vs_mbpo", "p_vs_best_fixed")


def merge_into_study_summary(path: Path, summary: dict) -> None:
    """The protocol's headline numbers beside the study summary's earlier keys (docs/study/
    summary.json): its commit, seeds, decision and, per arm, the table's columns."""
    study = json.loads(path.read_text()) if path.exists() else {}
    for key in ("protocol", "protocol_commit", "ppo_seeds", "eval_seeds", "long_horizon_seeds",
                "success_threshold", "decision"):
        study[key] = summary[key]
    for key in ("arms", "long_horizon"):
        study[key] = {name: {k: row.get(k) for k in ARM_KEYS} for name, row in summary[key].items()}
    path.write_text(json.dumps(study, indent=2) + "\n")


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


# ---- drawings: plain SVG, so the report needs nothing beyond NumPy and SciPy ----

PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#8c564b", "#e377c2", "#17becf"]


def svg(width: int, height: int, body: list[str]) -> str:
    return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{width}" height="{height}" '
            f'viewBox="0 0 {width} {height}" font-family="sans-serif" font-size="12">\n'
            f'<rect width="{width}" height="{height}" fill="white"/>\n' + "\n".join(body) + "\n</svg>\n")


def ticks(lo: float, hi: float, count: int = 6) -> list[float]:
    raw = (hi - lo) / max(count - 1, 1)
    step = 10 ** math.floor(math.log10(raw)) if raw > 0 else 1.0
    step *= min((m for m in (1, 2, 5, 10) if m * step >= raw), default=10)
    return [v * step for v in range(math.ceil(lo / step), math.floor(hi / step) + 1)]


def finals_svg(arms: dict, summary: dict) -> str:
    """Each arm's final-epoch returns, one dot a run, with the mean and its 95 % interval; the
    axis spans what was observed."""
    rows = [(name, d) for key in ("arms", "long_horizon") for name, d in summary[key].items() if d.get("n")]
    values = {name: list(d["finals"].values()) if "finals" in d else
              [arms[a][s][-1] for a in d["arms"] for s in arms[a] if finite(arms[a][s])] for name, d in rows}
    everything = [v for vs in values.values() for v in vs] or [0.0]
    lo, hi = min(everything), max(everything)
    pad = (hi - lo) * 0.05 or 1.0
    lo, hi = lo - pad, hi + pad
    left, right, top, row_h = 170, 30, 40, 26
    width, height = 900, top + row_h * len(rows) + 50
    x = lambda v: left + (v - lo) / (hi - lo) * (width - left - right)
    body = ['<text x="450" y="20" text-anchor="middle" font-size="14">Final-epoch return per run '
            '(dot), mean and 95 % interval (bar)</text>']
    for t in ticks(lo, hi):
        body.append(f'<line x1="{x(t):.1f}" y1="{top - 5}" x2="{x(t):.1f}" y2="{height - 45}" stroke="#ddd"/>')
        body.append(f'<text x="{x(t):.1f}" y="{height - 30}" text-anchor="middle">{t:g}</text>')
    body.append(f'<line x1="{x(SUCCESS):.1f}" y1="{top - 5}" x2="{x(SUCCESS):.1f}" y2="{height - 45}" '
                'stroke="#2ca02c" stroke-dasharray="4 3"/>' if lo < SUCCESS < hi else "")
    rng = np.random.default_rng(0)
    for i, (name, d) in enumerate(rows):
        y = top + row_h * i + row_h / 2
        color = PALETTE[i % len(PALETTE)]
        body.append(f'<text x="{left - 8}" y="{y + 4:.1f}" text-anchor="end">{name} (n {d["n"]})</text>')
        for v in values[name]:
            body.append(f'<circle cx="{x(v):.1f}" cy="{y + rng.uniform(-6, 6):.1f}" r="2.5" '
                        f'fill="{color}" fill-opacity="0.5"/>')
        mean, half = d.get("final_mean"), d.get("final_ci95")
        if mean is not None:
            if half is not None and math.isfinite(half):
                body.append(f'<line x1="{x(max(lo, mean - half)):.1f}" y1="{y:.1f}" '
                            f'x2="{x(min(hi, mean + half)):.1f}" y2="{y:.1f}" stroke="black" stroke-width="2"/>')
            body.append(f'<line x1="{x(mean):.1f}" y1="{y - 8:.1f}" x2="{x(mean):.1f}" y2="{y + 8:.1f}" '
                        'stroke="black" stroke-width="2"/>')
    body.append(f'<text x="{(left + width - right) / 2:.0f}" y="{height - 10}" text-anchor="middle">'
                f'final-epoch evaluation return (dashed: success threshold {SUCCESS:g})</text>')
    return svg(width, height, body)


def schedules_svg(sched: dict) -> str:
    """The share of runs training the model at each hyper-step, per controller arm, with the
    fixed arms' shares as dashed lines."""
    arms = [(name, d) for name, d in sched.items() if "n" in d and not name.startswith("long-")]
    steps = max((len(d["model_trained_share"]) for _, d in arms), default=1)
    left, right, top, bottom = 60, 190, 40, 50
    width, height = 900, 360
    x = lambda h: left + h / max(steps - 1, 1) * (width - left - right)
    y = lambda v: top + (1 - v) * (height - top - bottom)
    body = ['<text x="400" y="20" text-anchor="middle" font-size="14">Share of runs that train the model, '
            'per hyper-step (evaluation runs)</text>']
    for t in (0, 0.25, 0.5, 0.75, 1.0):
        body.append(f'<line x1="{left}" y1="{y(t):.1f}" x2="{width - right}" y2="{y(t):.1f}" stroke="#ddd"/>')
        body.append(f'<text x="{left - 6}" y="{y(t) + 4:.1f}" text-anchor="end">{t:g}</text>')
    per_epoch = next((d["hyper_steps_per_epoch"] for _, d in arms), 8)
    for h in range(0, steps, per_epoch):
        body.append(f'<text x="{x(h):.1f}" y="{height - bottom + 16}" text-anchor="middle">{h}</text>')
    legend = 0
    for name, dash in (("mbpo", "6 3"), ("best-fixed", "2 2")):
        share = sched[name]["model_trained_share"]
        body.append(f'<line x1="{left}" y1="{y(share):.1f}" x2="{width - right}" y2="{y(share):.1f}" '
                    f'stroke="black" stroke-dasharray="{dash}"/>')
        body.append(f'<text x="{width - right + 10}" y="{top + 14 * legend + 4}">- - {name} (fixed)</text>')
        legend += 1
    for i, (name, d) in enumerate(arms):
        color = PALETTE[i % len(PALETTE)]
        points = " ".join(f"{x(h):.1f},{y(v):.1f}" for h, v in enumerate(d["model_trained_share"]))
        body.append(f'<polyline points="{points}" fill="none" stroke="{color}" stroke-width="1.5"/>')
        body.append(f'<text x="{width - right + 10}" y="{top + 14 * legend + 4}" fill="{color}">'
                    f'{name} (n {d["n"]})</text>')
        legend += 1
    body.append(f'<text x="{(left + width - right) / 2:.0f}" y="{height - 10}" text-anchor="middle">'
                f'hyper-step ({per_epoch} an epoch)</text>')
    return svg(width, height, body)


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
    summary = report(args.docs, args.durations)
    print(table(summary))
    print(json.dumps(summary["decision"]))


if __name__ == "__main__":
    main()
