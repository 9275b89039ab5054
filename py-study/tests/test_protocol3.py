"""Protocol 3's report (autombpo_study.protocol3) on made-up results in the committed file format,
before any of its runs exist: a pooled controller well above both fixed arms rejects both primary
hypotheses upwards, no difference is "not shown" with its interval, Holm's procedure takes the
p values in the right order, an incomplete phase is described and never tested, the ablation's
three verdicts, ror-best picked by its training record and not by the evaluation seeds, PBT
scored by population, the pairs across phases that ran on one machine counted, and the headline
in the study summary. Every number is checked against SciPy on the same made-up values."""

import json
import re
import runpy
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from made_up import controller_run, curve, write_chunk
from test_committed import protocol_3_fields

from autombpo_study import protocol3 as sp3
from autombpo_study.stats import holm, mcnemar, t_interval

ROOT = Path(__file__).resolve().parents[2]
RECORD = ROOT / "docs" / "study" / "record"
SEEDS = list(range(6000, 6064))
PBT_SEEDS = list(range(6000, 6016))


def zero_mean(rng, scale: float) -> dict[int, float]:
    """Per seed ±d, the pairs (6000 + 2i, 6001 + 2i) cancelling: differences of mean exactly 0."""
    out = {}
    for i in range(0, len(SEEDS), 2):
        d = float(rng.uniform(10, scale))
        out[SEEDS[i]], out[SEEDS[i + 1]] = d, -d
    return out


def write_kit(kit: Path, seed: int, stage_means: list[float]) -> None:
    kit.mkdir(parents=True, exist_ok=True)
    (kit / "stages.jsonl").write_text("".join(
        json.dumps({"stage": i, "episodes": list(range(20 * i, 20 * i + 20)), "mean_return": m,
                    "best_return": max(stage_means[: i + 1])}) + "\n" for i, m in enumerate(stage_means)))
    (kit / "state.json").write_text(json.dumps({"seed": seed, "stage": len(stage_means), "finished": True,
                                                "best_return": max(stage_means),
                                                "best_stage": int(np.argmax(stage_means))}))


def pbt_report(seed: int, k: int, finals: list[float]) -> dict:
    knobs = {"real_ratio": 0.05, "policy_updates": 20, "rollout_length": 1, "model_train_every": 50}
    seeds = [seed] + [7000 + 16 * (m - 1) + k for m in range(1, len(finals))]
    return {"env": "Pendulum-v1", "population": len(finals), "events": [],
            "members": [{"member": m, "initial": knobs, "final": knobs, "returns": curve(f)} for m, f in enumerate(finals)],
            "trajectories": [{"member": m, "seed": seeds[m], "returns": curve(f)} for m, f in enumerate(finals)]}


def write_protocol(tmp_path: Path, auto: float = -300.0, fixed_zero: bool = False, ablation=None,
                   ror: dict | None = None, pbt: bool = False) -> Path:
    """Phase B's seven arms in chunks of 8 seeds; a seed's own effect (spread 150) is shared by
    every arm. The five controllers are centred on AUTO; with FIXED_ZERO the fixed arms are the
    pooled per-seed means ± d, the pairs cancelling (mean difference 0). ABLATION (trainings,
    final) adds nobonus-s1..3: each seed's model trainings shifted by trainings(seed) and final
    by final (None: ± d cancelling). ROR: run -> (evaluation centre, stage means). PBT: 16
    populations of 10."""
    study = tmp_path / "study"
    (study / "record").mkdir(parents=True)
    for name in ("config.toml", "baseline.json"):
        shutil.copy(RECORD / name, study / "record" / name)
    docs = study / "protocol-3"
    results = docs / "results"
    rng = np.random.default_rng(3)
    effect = {s: rng.normal(0, 150) for s in SEEDS}
    finals = {p: {s: auto + effect[s] + 15.0 * (p - 3) + rng.normal(0, 30) for s in SEEDS} for p in range(1, 6)}
    trainings = {p: {s: 20 + (s + p) % 4 for s in SEEDS} for p in range(1, 6)}
    pooled = {s: float(np.mean([finals[p][s] for p in range(1, 6)])) for s in SEEDS}
    if fixed_zero:
        fixed = {name: {s: pooled[s] + d for s, d in zero_mean(rng, 80).items()} for name in ("mbpo", "best-fixed")}
    else:
        fixed = {name: {s: centre + effect[s] + rng.normal(0, 30) for s in SEEDS}
                 for name, centre in (("mbpo", -700.0), ("best-fixed", -450.0))}
    for k in range(8):
        chunk = SEEDS[8 * k: 8 * k + 8]
        for name, f in fixed.items():
            write_chunk(results, name, k, {"seeds": chunk, "runs": [curve(f[s]) for s in chunk]})
        for p in range(1, 6):
            write_chunk(results, f"autombpo-s{p}", k, {"env": "Pendulum-v1", "controller": "best.ot", "acting": "sample",
                                                       "controller_runs": [controller_run(s, finals[p][s], trainings[p][s])
                                                                           for s in chunk], "fixed_runs": []})
    if ablation is not None:
        more, up = ablation
        for p in (1, 2, 3):
            shift = {s: up + rng.normal(0, 10) for s in SEEDS} if up is not None else zero_mean(rng, 60)
            for k in range(8):
                chunk = SEEDS[8 * k: 8 * k + 8]
                runs = [controller_run(s, finals[p][s] + shift[s], trainings[p][s] + more(s)) for s in chunk]
                write_chunk(results, f"nobonus-s{p}", k, {"acting": "sample", "controller_runs": runs})
    for r, (centre, stage_means) in (ror or {}).items():
        # Run 1's training is protocol 1's train-ror; the others protocol 3's own kits.
        write_kit(study / "protocol-1" / "train-ror" if r == 1 else docs / f"train-r{r}", 40000 + 100 * (r - 1), stage_means)
        for k in range(8):
            chunk = SEEDS[8 * k: 8 * k + 8]
            runs = [controller_run(s, centre + effect[s] + rng.normal(0, 30), 24) for s in chunk]
            write_chunk(results, f"ror-r{r}", k, {"acting": "sample", "controller_runs": runs})
    if pbt:
        for k, s in enumerate(PBT_SEEDS):
            # Member 0 near MBPO, the best member (member 7) well above the pooled controller.
            members = [-700.0 + effect[s]] + [-800.0 + effect[s] + 10 * m for m in range(1, 10)]
            members[7] = -100.0 + effect[s]
            write_chunk(results, "pbt", k, pbt_report(s, k, members))
    return docs


def strict_json(path: Path) -> dict:
    def refuse(name):
        raise ValueError(f"{name} in {path}")
    return json.loads(path.read_text(), parse_constant=refuse)


def read_finals(docs: Path, arm: str) -> dict[int, float]:
    """The arm's final returns straight from its chunk files, without the package's loaders."""
    out = {}
    for path in sorted((docs / "results" / arm).glob("c*.json")):
        chunk = json.loads(path.read_text())
        if "controller_runs" in chunk:
            out.update({r["seed"]: r["returns"][-1] for r in chunk["controller_runs"]})
        else:
            out.update({s: r[-1] for s, r in zip(chunk["seeds"], chunk["runs"])})
    return out


def pooled_means(docs: Path, arms: list[str]) -> list[float]:
    per_arm = [read_finals(docs, a) for a in arms]
    return [float(np.mean([f[s] for f in per_arm])) for s in SEEDS]


CONTROLLERS = [f"autombpo-s{p}" for p in range(1, 6)]


def test_autombpo_well_above_both_fixed_arms_rejects_both_upwards(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, auto=-300.0)
    summary = sp3.report(docs)
    pooled = pooled_means(docs, CONTROLLERS)
    h1, h2 = summary["primary"]["H1"], summary["primary"]["H2"]
    ps = {}
    for r, fixed in ((h1, "mbpo"), (h2, "best-fixed")):
        other = [read_finals(docs, fixed)[s] for s in SEEDS]
        expected = stats.ttest_rel(pooled, other)
        d = np.subtract(pooled, other)
        assert r["n"] == 64 and r["missing_seeds"] == 0 and not r["below_planned_power"]
        assert r["paired_t"] == pytest.approx(expected.statistic)
        assert r["paired_p"] == pytest.approx(expected.pvalue)
        assert r["mean_difference"] == pytest.approx(d.mean())
        half = stats.t.ppf(0.9875, 63) * d.std(ddof=1) / 8
        assert r["ci975"] == pytest.approx([d.mean() - half, d.mean() + half])
        assert r["ci95"][0] > r["ci975"][0] and r["ci95"][1] < r["ci975"][1]
        assert r["wilcoxon_p"] == pytest.approx(stats.wilcoxon(d).pvalue)
        assert r["welch_p"] == pytest.approx(stats.ttest_ind(pooled, other, equal_var=False).pvalue)
        assert r["rejected"] and r["direction"] == "up"
        ps[fixed] = expected.pvalue
    small, large = sorted(ps.values())
    assert sorted([h1["holm_p"], h2["holm_p"]]) == pytest.approx([2 * small, max(2 * small, large)])
    assert summary["decision"]["H1"] == "up" and summary["decision"]["H2"] == "up"
    assert summary["decision"]["protocol_1_confirmed"] is True
    lines = summary["decision"]["lines"]
    assert lines[0].startswith("AutoMBPO schedules MBPO better than MBPO's schedule on this problem (H1: ")
    assert lines[1].startswith("AutoMBPO schedules MBPO better than the best fixed schedule on this problem (H2: ")
    assert lines[2] == "Protocol 1's claim is confirmed."
    assert summary["arms"]["autombpo"]["n"] == 64 and summary["arms"]["autombpo"]["n_runs"] == 320
    assert summary["arms"]["autombpo"]["final_mean"] == pytest.approx(np.mean(pooled))
    # rliable on the per-seed values: 64 of them, not the 320 runs.
    assert summary["arms"]["autombpo"]["iqm"]["n"] == 64
    assert h1["improvement"]["n"] == [64, 64]
    strict_json(docs / "summary.json")
    table = (docs / "table.md").read_text()
    assert table.splitlines()[2] == lines[0]
    # Each secondary comparison of a controller against a fixed arm is computed, labelled uncorrected.
    s1 = next(c for c in summary["secondary"] if c["x"] == "autombpo-s1" and c["y"] == "mbpo")
    expected = stats.ttest_rel([read_finals(docs, "autombpo-s1")[s] for s in SEEDS],
                               [read_finals(docs, "mbpo")[s] for s in SEEDS])
    assert s1["uncorrected"] and s1["paired_p"] == pytest.approx(expected.pvalue) and s1["share_x_above"] == 1.0
    # A fixed arm trains every 50 (mbpo) or 25 (best-fixed) real steps: 24 or 48 a 6-epoch run.
    assert summary["arms"]["mbpo"]["model_trainings_per_run"] == pytest.approx(24)
    assert summary["arms"]["best-fixed"]["model_trainings_per_run"] == pytest.approx(48)
    assert s1["trainings"]["mean_difference"] == pytest.approx(np.mean([20 + (s + 1) % 4 for s in SEEDS]) - 24)


def test_no_difference_is_not_shown_with_its_interval(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, fixed_zero=True)
    summary = sp3.report(docs)
    pooled = pooled_means(docs, CONTROLLERS)
    for key, fixed in (("H1", "mbpo"), ("H2", "best-fixed")):
        r = summary["primary"][key]
        d = np.subtract(pooled, [read_finals(docs, fixed)[s] for s in SEEDS])
        assert r["mean_difference"] == pytest.approx(0, abs=1e-9)
        assert r["paired_p"] == pytest.approx(stats.ttest_rel(pooled, [read_finals(docs, fixed)[s] for s in SEEDS]).pvalue)
        assert r["paired_p"] > 0.9 and not r["rejected"] and r["direction"] is None
        half = stats.t.ppf(0.975, 63) * d.std(ddof=1) / 8
        assert r["ci95"] == pytest.approx([-half, half], abs=1e-6)
    lines = summary["decision"]["lines"]
    h1 = summary["primary"]["H1"]
    assert lines[0] == (f"The difference between AutoMBPO and MBPO's schedule is not shown (H1: mean difference "
                        f"{h1['mean_difference']:.1f} over 64 seeds, 95 % CI [{h1['ci95'][0]:.1f}, {h1['ci95'][1]:.1f}], "
                        f"97.5 % CI [{h1['ci975'][0]:.1f}, {h1['ci975'][1]:.1f}]).")
    assert lines[1].startswith("The difference between AutoMBPO and the best fixed schedule is not shown (H2: ")
    assert lines[2] == "Protocol 1's claim is not confirmed."
    assert summary["decision"]["protocol_1_confirmed"] is False
    assert not any("better" in line or "below" in line for line in lines)


@pytest.mark.parametrize("p, rejected, adjusted", [
    # The smaller passes 0.025, the larger fails 0.05: only the smaller is rejected.
    ({"H1": 0.06, "H2": 0.01}, {"H1": False, "H2": True}, {"H1": 0.06, "H2": 0.02}),
    # The smaller fails 0.025: neither is rejected, though both are below 0.05.
    ({"H1": 0.03, "H2": 0.04}, {"H1": False, "H2": False}, {"H1": 0.06, "H2": 0.06}),
    # Both pass their steps (0.02 < 0.025, 0.04 < 0.05).
    ({"H1": 0.02, "H2": 0.04}, {"H1": True, "H2": True}, {"H1": 0.04, "H2": 0.04}),
    # An undefined test is never rejected and keeps the family at two.
    ({"H1": 0.02, "H2": None}, {"H1": True, "H2": False}, {"H1": 0.04, "H2": None}),
    ({"H1": 0.03, "H2": None}, {"H1": False, "H2": False}, {"H1": 0.06, "H2": None}),
])
def test_holm_takes_the_smaller_p_first(p: dict, rejected: dict, adjusted: dict) -> None:
    out = holm(p, 0.05)
    assert {k: v["rejected"] for k, v in out.items()} == rejected
    assert {k: v["adjusted_p"] for k, v in out.items()} == pytest.approx(adjusted)
    smaller = min((k for k in p if p[k] is not None), key=p.get)
    assert out[smaller]["threshold"] == 0.025
    # The family as the report makes it: the decision follows Holm's, not each p against 0.05.
    fam = sp3.family({k: {"paired_p": v, "mean_difference": 5.0, "below_planned_power": False, "missing_seeds": 0,
                          "n": 64} for k, v in p.items()})
    lines = sp3.decisions(fam, True, {})
    assert lines[0].startswith("AutoMBPO schedules MBPO better than MBPO's schedule" if rejected["H1"]
                               else "The difference between AutoMBPO and MBPO's schedule is not shown")
    assert lines[1].startswith("AutoMBPO schedules MBPO better than the best fixed schedule" if rejected["H2"]
                               else "The difference between AutoMBPO and the best fixed schedule is not shown")


def test_holm_rejected_downwards_says_below_the_best_fixed_schedule() -> None:
    fam = sp3.family({"H1": {"paired_p": 0.5, "mean_difference": 10.0, "below_planned_power": False, "missing_seeds": 0},
                      "H2": {"paired_p": 0.001, "mean_difference": -90.0, "below_planned_power": False,
                             "missing_seeds": 0}})
    lines = sp3.decisions(fam, True, {})
    assert lines[1].startswith("AutoMBPO schedules MBPO below the best fixed schedule on this problem")
    assert fam["H2"]["holm_p"] == pytest.approx(0.002) and fam["H1"]["holm_p"] == pytest.approx(0.5)


def test_t_interval_and_mcnemar_against_scipy() -> None:
    d = [3.0, -1.0, 4.0, 1.0, 5.0, 9.0, 2.0, 6.0]
    lo, hi = t_interval(d, 0.975)
    res = stats.ttest_1samp(d, 0).confidence_interval(0.975)
    assert (lo, hi) == pytest.approx((res.low, res.high))
    assert t_interval([2.0, 2.0], 0.95) is None and t_interval([1.0], 0.95) is None
    a = {s: s % 3 == 0 for s in range(20)}
    b = {s: s % 2 == 0 for s in range(20)}
    m = mcnemar(a, b)
    only_a = sum(a[s] and not b[s] for s in range(20))
    only_b = sum(b[s] and not a[s] for s in range(20))
    assert (m["only_x"], m["only_y"]) == (only_a, only_b)
    assert m["p"] == pytest.approx(stats.binomtest(only_a, only_a + only_b).pvalue)


def test_an_incomplete_phase_b_is_described_and_not_tested(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, auto=-300.0)
    (docs / "results" / "autombpo-s5" / "c7.json").unlink()
    summary = sp3.report(docs, draw=True)
    assert summary["phases"]["B"] == {"name": "primary", "arms": ["mbpo", "best-fixed", *CONTROLLERS],
                                      "runs_landed": 440, "runs_planned": 448, "unit": "run", "complete": False}
    assert summary["primary"] == {} and summary["decision"]["complete"] is False
    assert "H1" not in summary["decision"] and summary["decision"]["protocol_1_confirmed"] is False
    assert summary["decision"]["lines"] == [
        "Phase B (primary) is incomplete (440 of 448 runs landed): protocol 3 makes no claim about AutoMBPO "
        "against either fixed schedule."]
    # What landed is described: n and means, the pooled arm on the seeds all five controllers ran.
    arms = summary["arms"]
    assert arms["autombpo-s5"]["n"] == 56 and arms["autombpo-s5"]["missing"] == SEEDS[56:]
    assert arms["autombpo"]["n"] == 56
    assert arms["mbpo"]["final_mean"] == pytest.approx(np.mean(list(read_finals(docs, "mbpo").values())))
    # No test of a phase that has not landed: secondary ones neither.
    assert all(c.get("computed") is False and "phase B (primary) incomplete" in c["reason"]
               for c in summary["secondary"])
    assert summary["ablation"]["computed"] is False
    table = (docs / "table.md").read_text()
    assert "Not computed: phase B (primary) is incomplete." in table
    assert "| B (primary) |" in table and "no (incomplete)" in table
    strict_json(docs / "summary.json")
    assert (docs / "finals.svg").exists() and not (docs / "paired.svg").exists()


def test_failed_runs_count_as_landed_and_too_many_lower_the_power(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, auto=-300.0)
    path = docs / "results" / "autombpo-s2" / "c0.json"
    chunk = json.loads(path.read_text())
    for run in chunk["controller_runs"][:7]:
        run["returns"][-1] = None  # serde_json writes a NaN return as null
    path.write_text(json.dumps(chunk))
    summary = sp3.report(docs)
    assert summary["phases"]["B"]["complete"] is True
    h1 = summary["primary"]["H1"]
    assert h1["n"] == 57 and h1["missing_seeds"] == 7 and h1["below_planned_power"] is True
    assert summary["arms"]["autombpo-s2"]["failed"] == SEEDS[:7]
    assert "H1 misses 7 of 64 seeds (more than 6): its power is below the plan's." in summary["decision"]["lines"]


@pytest.mark.parametrize("more, up, verdict", [
    (lambda s: 5 + s % 2, 60.0, "supported"),
    (lambda s: 5 + s % 2, None, "mechanism only"),
    (lambda s: -5 - s % 2, 60.0, "not supported"),
    (lambda s: (s % 2) * 2 - 1, 60.0, "not supported"),  # ± 1 cancelling: A1 not rejected
])
def test_the_ablation_verdicts(tmp_path: Path, more, up, verdict: str) -> None:
    docs = write_protocol(tmp_path, ablation=(more, up))
    summary = sp3.report(docs)
    a = summary["ablation"]
    assert a["computed"] and a["verdict"] == verdict
    trainings = [float(np.mean([more(s)] * 3)) for s in SEEDS]
    assert a["A1"]["n"] == 64 and a["A1"]["mean_difference"] == pytest.approx(np.mean(trainings))
    if np.ptp(trainings):
        assert a["A1"]["paired_p"] == pytest.approx(stats.ttest_1samp(trainings, 0).pvalue)
    nobonus = pooled_means(docs, [f"nobonus-s{p}" for p in (1, 2, 3)])
    auto = pooled_means(docs, CONTROLLERS[:3])
    assert a["A2"]["paired_p"] == pytest.approx(stats.ttest_rel(nobonus, auto).pvalue)
    assert a["A2"]["mean_difference"] == pytest.approx(np.mean(nobonus) - np.mean(auto))
    assert f"Verdict on the explanation: **{verdict}**." in (docs / "table.md").read_text()
    beside = {c["y"]: c for c in summary["secondary"] if c["x"] == "nobonus"}
    assert set(beside) == {"mbpo", "best-fixed"} and all(c["n"] == 64 for c in beside.values())


def test_ror_best_is_chosen_by_its_training_record_not_its_evaluation(tmp_path: Path) -> None:
    # r1 trained best (-700 at its best stage) and evaluates lowest; r2 evaluates highest; r3 ties
    # r1's training record and loses the tie to the lower R.
    ror = {1: (-600.0, [-900.0, -700.0, -800.0, -1000.0, -750.0]),
           2: (-250.0, [-1000.0, -950.0, -900.0, -1100.0, -1200.0]),
           3: (-400.0, [-800.0, -1000.0, -700.0, -900.0, -900.0])}
    docs = write_protocol(tmp_path, ror=ror)
    summary = sp3.report(docs, draw=True)
    r = summary["ror"]
    assert r["best"] == "ror-r1" and r["highest_evaluation_mean"] == "ror-r2"
    assert r["training"]["ror-r1"]["best_stage_return"] == -700.0
    assert r["arm"] == ["ror-r1", "ror-r2", "ror-r3"] and r["tested"] and "6 were planned" in r["note"]
    arms = summary["arms"]
    r1 = read_finals(docs, "ror-r1")
    assert arms["ror-best"]["final_mean"] == pytest.approx(np.mean(list(r1.values())))
    assert arms["ror-r2"]["final_mean"] > arms["ror-r1"]["final_mean"]
    best_vs = next(c for c in summary["secondary"] if c["x"] == "ror-best" and c["y"] == "mbpo")
    mbpo = read_finals(docs, "mbpo")
    assert best_vs["paired_p"] == pytest.approx(stats.ttest_rel([r1[s] for s in SEEDS], [mbpo[s] for s in SEEDS]).pvalue)
    pooled = next(c for c in summary["secondary"] if c["x"] == "ror" and c["y"] == "autombpo")
    expected = np.subtract(pooled_means(docs, ["ror-r1", "ror-r2", "ror-r3"]), pooled_means(docs, CONTROLLERS))
    assert pooled["mean_difference"] == pytest.approx(expected.mean())
    assert "| ror-r1 | 40000 | yes |" in (docs / "table.md").read_text()


def test_fewer_than_three_ror_runs_are_described_without_tests(tmp_path: Path) -> None:
    ror = {1: (-600.0, [-700.0] * 5), 2: (-250.0, [-900.0] * 5)}
    docs = write_protocol(tmp_path, ror=ror)
    summary = sp3.report(docs)
    assert summary["phases"]["D1"]["complete"] is False and summary["ror"]["tested"] is False
    assert summary["ror"]["best"] == "ror-r1" and summary["arms"]["ror-r2"]["n"] == 64
    rors = [c for c in summary["secondary"] if c["x"].startswith("ror")]
    assert rors and all(c.get("computed") is False and "descriptive only" in c["reason"] for c in rors)


def test_pbt_is_its_best_member_and_member_0_by_population(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, pbt=True)
    summary = sp3.report(docs)
    assert summary["phases"]["E"]["complete"] is True and summary["phases"]["E"]["runs_landed"] == 16
    populations = summary["pbt"]["populations"]
    assert [p["seed"] for p in populations.values()] == PBT_SEEDS
    assert all(p["best_member"] == 7 and p["best_member_seed"] == 7000 + 16 * 6 + k
               for k, p in enumerate(populations.values()))
    mbpo = read_finals(docs, "mbpo")
    best = next(c for c in summary["secondary"] if c["x"] == "pbt-best" and c["y"] == "mbpo")
    best_finals = [p["best_final"] for p in populations.values()]
    assert best["n"] == 16
    assert best["paired_p"] == pytest.approx(stats.ttest_rel(best_finals, [mbpo[s] for s in PBT_SEEDS]).pvalue)
    assert summary["arms"]["pbt-member0"]["n"] == 16
    assert summary["arms"]["pbt-member0"]["final_mean"] == pytest.approx(
        np.mean([p["member0_final"] for p in populations.values()]))


def test_without_results_every_arm_is_missing_and_nothing_is_tested(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path)
    shutil.rmtree(docs / "results")
    summary = sp3.report(docs, draw=True)
    assert summary["primary"] == {} and summary["pbt"]["run"] is False
    assert all(row["n"] == 0 for row in summary["arms"].values())
    assert "PBT not run" in (docs / "table.md").read_text()
    strict_json(docs / "summary.json")


def test_the_command_writes_the_summary_the_table_and_the_plots(tmp_path: Path, monkeypatch, capsys) -> None:
    docs = write_protocol(tmp_path, ablation=(lambda s: 5 + s % 2, 60.0))
    monkeypatch.setattr(sys, "argv", ["protocol3", str(docs)])
    runpy.run_module("autombpo_study.protocol3", run_name="__main__", alter_sys=True)
    out = capsys.readouterr().out
    decision = json.loads(out.splitlines()[-1])
    assert decision["complete"] is True and decision["H1"] == "up"
    summary = strict_json(docs / "summary.json")
    assert summary["protocol"] == "docs/study/PROTOCOL-3.md" and summary["unit"] == "evaluation seed"
    assert set(summary["hyper_rewards"]) == {"0.05", "0.021", "0.0"}
    assert (docs / "table.md").read_text() in out
    for name in ("paired", "finals", "curves"):
        assert (docs / f"{name}.svg").exists() and (docs / f"{name}.png").exists()


def land(docs: Path, arm: str, k: int, machine: str) -> None:
    """The chunk file as a phase chunk lands it: naming its machine."""
    path = docs / "results" / arm / f"c{k}.json"
    path.write_text(json.dumps({**json.loads(path.read_text()), "landed": {"unit": f"x/c{k}", "machine": machine}}))


def test_pairs_across_phases_count_those_on_one_machine(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, ablation=(lambda s: 5 + s % 2, 60.0))
    for k in range(8):
        for arm in ("mbpo", "best-fixed", *CONTROLLERS):
            land(docs, arm, k, "b" if k < 4 else "c")
        # Phase C: c0-c2 on phase B's machine, c3 on another, c4-c6 on B's but for nobonus-s2's
        # c5, c7 names no machine.
        for p in (1, 2, 3):
            if k < 7:
                land(docs, f"nobonus-s{p}", k, "d" if (k == 5 and p == 2) else "b" if k < 3 else "c")
    summary = sp3.report(docs)
    expected = {"pairs": 64, "one_machine": 40, "machine_unknown": 8}
    a = summary["ablation"]
    assert a["A1"]["machine_sharing"] == a["A2"]["machine_sharing"] == expected
    beside = {c["y"]: c for c in summary["secondary"] if c["x"] == "nobonus"}
    assert beside["mbpo"]["machine_sharing"] == beside["best-fixed"]["machine_sharing"] == expected
    # A comparison within phase B reports none: its pairs share a machine chunk by chunk.
    within = next(c for c in summary["secondary"] if c["x"] == "autombpo-s1" and c["y"] == "mbpo")
    assert "machine_sharing" not in within
    table = (docs / "table.md").read_text()
    assert "A1 40 of 64, 8 with a machine not recorded" in table
    study = json.loads((docs.parent / "summary.json").read_text())
    assert study["protocol_3"]["ablation"]["A2"]["machine_sharing"] == expected


def test_the_headline_lands_in_the_study_summary_every_field_documented(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, ablation=(lambda s: 5 + s % 2, 60.0))
    study_path = docs.parent / "summary.json"
    # The committed study summary, protocols 1 and 2 kept beside protocol 3's headline.
    shutil.copy(ROOT / "docs" / "study" / "summary.json", study_path)
    summary = sp3.report(docs)
    study = json.loads(study_path.read_text())
    assert list(study) == list(sp3.study_summary.TOP_LEVEL)
    committed = json.loads((ROOT / "docs" / "study" / "summary.json").read_text())
    assert study["protocol_1"] == committed["protocol_1"] and study["withdrawn"] == committed["withdrawn"]
    head = study["protocol_3"]
    assert head["decision"] == summary["decision"] and head["primary"]["H1"]["paired_p"] == summary["primary"]["H1"]["paired_p"]
    assert head["arms"]["autombpo"]["n"] == 64 and head["arms"]["autombpo"]["iqm"] == summary["arms"]["autombpo"]["iqm"]["iqm"]
    assert head["phases"]["B"] == {"name": "primary", "complete": True, "runs_landed": 448, "runs_planned": 448}
    doc = (ROOT / "docs" / "study" / "SUMMARY.md").read_text()
    documented = set(re.findall(r"`([A-Za-z0-9_]+)`", doc))
    fields = protocol_3_fields(head)
    assert not fields - documented, sorted(fields - documented)
