"""Protocol 2's report (autombpo_study.protocol2) on small made-up results: a constructed
argmax − sample difference is found and identical arms show none, the primary test pairs the
per-seed means of the three PPO seeds, a partial protocol and a failed run are reported as such."""

import json
import runpy
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy import stats

from made_up import controller_run, curve, write_chunk

from autombpo_study import protocol2 as sp2

ROOT = Path(__file__).resolve().parents[2]
CONFIG = ROOT / "docs" / "study" / "record" / "config.toml"
SEEDS = list(range(5000, 5016))


def write_protocol(tmp_path: Path, shift: float, noise: bool = True) -> Path:
    """The protocol's 8 arms in chunks of 8 seeds. A seed's own effect (spread 150) is shared by
    every arm, so only a paired test sees a shift of 50; argmax = sample + SHIFT (+ noise), and
    with a shift argmax trains the model 4 or 5 times more a run."""
    study = tmp_path / "study"
    (study / "record").mkdir(parents=True)
    shutil.copy(CONFIG, study / "record" / "config.toml")
    docs = study / "protocol-2"
    results = docs / "results"
    rng = np.random.default_rng(7)
    effect = {s: rng.normal(0, 150) for s in SEEDS}
    for k in range(2):
        chunk = SEEDS[8 * k: 8 * k + 8]
        for arm, centre in (("mbpo", -700.0), ("best-fixed", -450.0)):
            write_chunk(results, arm, k, {"seeds": chunk, "runs": [curve(centre + effect[s] + rng.normal(0, 20))
                                                                  for s in chunk]})
        for ppo, offset in ((1, -20.0), (2, 0.0), (3, 20.0)):
            sample = {s: -500.0 + effect[s] + offset + rng.normal(0, 20) for s in chunk}
            argmax = {s: v + shift + (rng.normal(0, 10) if noise else 0.0) for s, v in sample.items()}
            more = {s: (4 + s % 2 if shift else 0) for s in chunk}
            for acting, finals in (("sample", sample), ("argmax", argmax)):
                runs = [controller_run(s, finals[s], 20 + s % 3 + (more[s] if acting == "argmax" else 0))
                        for s in chunk]
                write_chunk(results, f"{acting}-s{ppo}", k, {"env": "Pendulum-v1", "controller": "best.ot",
                                                              "acting": acting, "controller_runs": runs,
                                                              "fixed_runs": []})
    return docs


def strict_json(path: Path) -> dict:
    """summary.json as a strict JSON reader sees it: NaN or Infinity is an error."""
    def refuse(name):
        raise ValueError(f"{name} in {path}")
    return json.loads(path.read_text(), parse_constant=refuse)


@pytest.mark.parametrize("shift, direction", [(50.0, "higher"), (-50.0, "lower")])
def test_a_constructed_difference_is_found(tmp_path: Path, shift: float, direction: str) -> None:
    summary = sp2.report(write_protocol(tmp_path, shift), None)
    primary = summary["primary"]
    assert primary["n"] == 16
    assert primary["mean_difference"] == pytest.approx(shift, abs=10)
    assert primary["paired_p"] < 0.05 and primary["wilcoxon_p"] < 0.05
    lo, hi = primary["ci95"]
    assert lo < shift < hi and (lo > 0 if shift > 0 else hi < 0)
    assert summary["decision"] == {"complete": True, "argmax_differs": True, "direction": direction}
    for s in ("s1", "s2", "s3"):
        assert summary["per_ppo_seed"][s]["n"] == 16
        assert summary["per_ppo_seed"][s]["mean_difference"] == pytest.approx(shift, abs=10)
        assert summary["per_ppo_seed"][s]["paired_p"] < 0.05
    # Argmax's runs train the model 4 or 5 times more (4.5 on average over the seeds).
    assert summary["model_trainings"]["n"] == 16
    assert summary["model_trainings"]["mean_difference"] == pytest.approx(4.5)
    assert summary["model_trainings"]["paired_p"] < 0.05
    arms = summary["arms"]
    assert arms["argmax"]["model_trainings_per_run"] == pytest.approx(arms["sample"]["model_trainings_per_run"] + 4.5)


def test_identical_arms_show_no_difference(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, 0.0, noise=False)
    summary = sp2.report(docs, None)
    assert summary["primary"]["n"] == 16 and summary["primary"]["mean_difference"] == 0
    assert summary["primary"]["paired_p"] is None  # every difference 0: no test to make
    assert summary["decision"] == {"complete": True, "argmax_differs": False, "direction": None}
    assert summary["arms"]["argmax"]["final_mean"] == summary["arms"]["sample"]["final_mean"]
    strict_json(docs / "summary.json")
    assert "The data do not show a difference." in (docs / "table.md").read_text()


@pytest.mark.filterwarnings("ignore::RuntimeWarning")  # SciPy's, on the constant values
def test_statistics_undefined_on_constant_returns_are_null(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, 0.0, noise=False)
    for path in (docs / "results").glob("*/c*.json"):
        chunk = json.loads(path.read_text())
        for run in chunk.get("controller_runs", []):
            run["returns"][-1] = -400.0
        for run in chunk.get("runs", []):
            run[-1] = -400.0
        path.write_text(json.dumps(chunk))
    summary = sp2.report(docs, None)
    assert summary["vs_fixed"]["argmax"]["vs_mbpo"]["welch_p"] is None
    assert summary["arms"]["argmax"]["final_std"] == 0
    strict_json(docs / "summary.json")


def test_a_partial_protocol_reports_what_it_has(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, 50.0)
    (docs / "results" / "argmax-s2" / "c1.json").unlink()
    shutil.rmtree(docs / "results" / "mbpo")
    summary = sp2.report(docs, None, draw=True)
    arms = summary["arms"]
    assert summary["decision"]["complete"] is False
    assert arms["argmax-s2"]["n"] == 8 and arms["argmax-s2"]["missing"] == SEEDS[8:]
    assert arms["argmax"]["n"] == 40 and arms["argmax"]["n_seeds"] == 8
    assert arms["mbpo"]["n"] == 0 and all(row["p_vs_mbpo"] is None for row in arms.values())
    assert arms["sample"]["p_vs_best_fixed"] is not None
    # The primary test pairs the seeds both pooled arms have: those all three PPO seeds ran.
    assert summary["primary"]["n"] == 8
    assert summary["per_ppo_seed"]["s2"]["n"] == 8 and summary["per_ppo_seed"]["s1"]["n"] == 16
    assert summary["vs_fixed"]["argmax"]["vs_mbpo"] == {"n": [8, 0]}
    strict_json(docs / "summary.json")
    assert "(Protocol incomplete.)" in (docs / "table.md").read_text()
    assert (docs / "curves.svg").exists() and (docs / "paired.svg").exists()


def test_a_protocol_without_results_reports_every_arm_missing(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, 50.0)
    shutil.rmtree(docs / "results")
    summary = sp2.report(docs, None)
    assert summary["decision"] == {"complete": False, "argmax_differs": False, "direction": None}
    assert summary["primary"] == {"n": 0} and all(row["n"] == 0 for row in summary["arms"].values())


def test_a_non_finite_return_is_a_failed_run(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, 50.0)
    results = docs / "results"
    # serde_json writes a NaN return as null; Python's json as NaN.
    c0 = json.loads((results / "sample-s1" / "c0.json").read_text())
    kept = [r["returns"][-1] for r in c0["controller_runs"] if r["seed"] != 5003]
    next(r for r in c0["controller_runs"] if r["seed"] == 5003)["returns"][-1] = None
    (results / "sample-s1" / "c0.json").write_text(json.dumps(c0))
    c1 = json.loads((results / "argmax-s3" / "c1.json").read_text())
    next(r for r in c1["controller_runs"] if r["seed"] == 5010)["returns"][2] = float("nan")
    (results / "argmax-s3" / "c1.json").write_text(json.dumps(c1))
    summary = sp2.report(docs, None)
    arms = summary["arms"]
    assert arms["sample-s1"]["n"] == 15 and arms["sample-s1"]["failed"] == [5003]
    assert arms["argmax-s3"]["n"] == 15 and arms["argmax-s3"]["failed"] == [5010]
    c1_finals = [float(v) for s, v in arms["sample-s1"]["finals"].items() if int(s) >= 5008]
    assert arms["sample-s1"]["final_mean"] == pytest.approx(np.mean(kept + c1_finals))
    assert arms["sample"]["n"] == 47 and arms["sample"]["n_seeds"] == 15
    assert "5003" not in arms["sample"]["per_seed_means"]
    assert summary["primary"]["n"] == 14 and summary["model_trainings"]["n"] == 14
    assert summary["per_ppo_seed"]["s1"]["n"] == 15
    assert summary["schedules"]["sample-s1"]["n"] == 15
    # Every run ran: the failed ones are counted as missing, not waited for.
    assert summary["decision"]["complete"] is True
    strict_json(docs / "summary.json")


def test_the_primary_test_pairs_per_seed_means_of_the_three_ppo_seeds(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, 50.0)
    summary = sp2.report(docs, None)
    per_seed = {}
    for acting in ("sample", "argmax"):
        runs = {}
        for ppo in (1, 2, 3):
            for k in (0, 1):
                chunk = json.loads((docs / "results" / f"{acting}-s{ppo}" / f"c{k}.json").read_text())
                for r in chunk["controller_runs"]:
                    runs.setdefault(r["seed"], []).append(r["returns"][-1])
        assert all(len(v) == 3 for v in runs.values())
        per_seed[acting] = [float(np.mean(runs[s])) for s in SEEDS]
    primary = summary["primary"]
    assert primary["n"] == 16  # the seeds, not the 48 runs
    assert summary["arms"]["argmax"]["n"] == 48 and summary["arms"]["argmax"]["n_seeds"] == 16
    assert summary["arms"]["argmax"]["per_seed_means"]["5005"] == pytest.approx(per_seed["argmax"][5])
    expected = stats.ttest_rel(per_seed["argmax"], per_seed["sample"])
    assert primary["paired_t"] == pytest.approx(expected.statistic)
    assert primary["paired_p"] == pytest.approx(expected.pvalue)
    assert primary["mean_difference"] == pytest.approx(np.mean(per_seed["argmax"]) - np.mean(per_seed["sample"]))
    # Against the fixed arms: 16 per-seed means against 16 runs, and the pooled arm's p is Welch's.
    vs_best = summary["vs_fixed"]["sample"]["vs_best_fixed"]
    assert vs_best["n"] == [16, 16] and vs_best["paired_n"] == 16
    assert summary["arms"]["sample"]["p_vs_best_fixed"] == vs_best["welch_p"]


def test_a_result_under_the_other_actings_arm_is_refused(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, 50.0)
    path = docs / "results" / "argmax-s1" / "c0.json"
    path.write_text(json.dumps(json.loads(path.read_text()) | {"acting": "sample"}))
    with pytest.raises(ValueError, match="acting 'sample' in arm argmax-s1"):
        sp2.report(docs, None)


def test_the_command_writes_the_summary_and_the_table(tmp_path: Path, monkeypatch, capsys) -> None:
    docs = write_protocol(tmp_path, 50.0)
    durations = tmp_path / "durations.tsv"
    durations.write_text("p2\t3600\np2\t1800\nreport\t36\n")
    # The command (python -m autombpo_study.protocol2), run in this process so that it bootstraps
    # as few times as the rest.
    monkeypatch.setattr(sys, "argv", ["protocol2", str(docs), "--durations", str(durations)])
    runpy.run_module("autombpo_study.protocol2", run_name="__main__", alter_sys=True)
    out = capsys.readouterr().out
    assert json.loads(out.splitlines()[-1]) == {"complete": True, "argmax_differs": True, "direction": "higher"}
    summary = strict_json(docs / "summary.json")
    assert summary["hours_by_phase"] == {"p2": 1.5, "report": 0.01}
    assert summary["protocol"] == "docs/study/PROTOCOL-2.md" and summary["eval_seeds"] == SEEDS
    table = (docs / "table.md").read_text()
    assert table in out
    arms = table.split("Primary test")[0]
    assert len([line for line in arms.splitlines() if line.startswith("| ")]) == 2 + 10  # header, 10 arms
    assert "### rliable: probability of improvement" in table
    for name in ("paired", "finals", "curves", "profiles", "improvement", "schedules"):
        assert (docs / f"{name}.svg").exists() and (docs / f"{name}.png").exists()


def test_a_protocol_without_a_seed_that_all_ppo_seeds_ran_claims_no_result(tmp_path: Path) -> None:
    docs = write_protocol(tmp_path, 50.0)
    for s in (2, 3):
        for acting in ("argmax", "sample"):
            shutil.rmtree(docs / "results" / f"{acting}-s{s}")
    summary = sp2.report(docs, None)
    assert summary["primary"]["n"] == 0 and summary["decision"]["argmax_differs"] is False
    text = (docs / "table.md").read_text()
    assert "Too few seeds with both pooled arms for a test. (Protocol incomplete.)" in text
    assert "The data do not show a difference." not in text
