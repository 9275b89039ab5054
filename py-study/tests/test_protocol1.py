"""Protocol 1's report (autombpo_study.protocol1) on small made-up results: the pooled arm's tests
on per-seed means, a training kit's returns from the attempt that counted, the schedules against
the fixed arms, rliable's numbers beside the protocol's, the study summary and the drawings."""

import json
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from made_up import write_chunk

from autombpo_study import protocol1 as sp
from autombpo_study import results, robust, summary

CONFIG = """
preset = "study-pendulum"
[env]
name = "Pendulum-v1"
[mbpo]
epoch_length = 200
n_epochs = 2
fixed_model_train_every = 50
[mbpo.fixed]
real_ratio = 0.05
policy_updates = 20
[hyper]
hyper_step = 25
reward_scale = 300.0
model_decision_bonus = 0.05
"""
BASELINE = [-1300.0, -1000.0]


def controller_run(seed: int, returns: list[float], trained: list[bool]) -> dict:
    steps = len(trained)
    return {"seed": seed, "returns": returns,
            "schedule": {"model_trained": trained, "real_ratio": [0.1] * steps, "policy_updates": [10] * steps}}


@pytest.fixture
def docs(tmp_path: Path) -> Path:
    study = tmp_path / "study"
    (study / "record").mkdir(parents=True)
    (study / "record" / "config.toml").write_text(CONFIG)
    (study / "record" / "baseline.json").write_text(json.dumps({"curve": BASELINE}))
    docs = study / "protocol-1"
    results = docs / "results"
    rng = __import__("numpy").random.default_rng(1)
    seeds = list(range(3000, 3032))
    for k in range(4):
        chunk = seeds[8 * k: 8 * k + 8]
        for arm, centre in (("mbpo", -700.0), ("best-fixed", -300.0)):
            write_chunk(results, arm, k, {"seeds": chunk, "runs": [[-1200.0, centre + rng.normal(0, 50)] for _ in chunk]})
        for s, centre in ((1, -250.0), (2, -350.0), (3, -300.0)):
            runs = [controller_run(seed, [-1100.0, centre + rng.normal(0, 50)], [True] * 8 + [seed % 2 == 0] * 8)
                    for seed in chunk]
            write_chunk(results, f"autombpo-s{s}", k, {"controller_runs": runs, "fixed_runs": []})
    return docs


def test_the_pooled_arm_is_tested_on_its_per_seed_means(docs: Path) -> None:
    summary = sp.report(docs, None)
    pooled = summary["arms"]["autombpo"]
    assert pooled["n"] == 96 and pooled["n_seeds"] == 32
    assert pooled["vs_mbpo"]["n"] == [32, 32] and pooled["vs_mbpo"]["paired_n"] == 32
    assert pooled["vs_mbpo"]["welch_p"] < 1e-6 and pooled["vs_mbpo"]["mean_difference"] > 0
    # Centred at -300 like best-fixed: not below it.
    assert pooled["vs_best_fixed"]["welch_p_below"] >= 0.05
    assert summary["decision"] == {"complete": True, "beats_mbpo": True, "not_below_best_fixed": True}
    means = pooled["per_seed_means"]
    arms, _ = results.load_results(docs / "results")
    expected = sum(arms[f"autombpo-s{s}"][3005][-1] for s in (1, 2, 3)) / 3
    assert means["3005"] == pytest.approx(expected)


def test_the_study_summary_gets_the_protocols_headline_beside_what_it_holds(docs: Path) -> None:
    withdrawn = {summary.WITHDRAWN: {"p_value": 0.014}}
    (docs.parent / "summary.json").write_text(json.dumps({"protocol_2": {"x": 1}, "withdrawn": withdrawn}))
    report = sp.report(docs, None)
    study = json.loads((docs.parent / "summary.json").read_text())
    assert list(study) == ["schema", "method", "env", "preset", "protocol_1", "protocol_2", "withdrawn"]
    assert study["withdrawn"] == withdrawn and study["protocol_2"] == {"x": 1}
    assert study["env"] == "Pendulum-v1" and study["preset"] == "study-pendulum"
    p1 = study["protocol_1"]
    assert p1["eval_seeds"] == list(range(3000, 3032)) and p1["ppo_seeds"] == [1, 2, 3]
    assert set(p1["arms"]) == {"mbpo", "best-fixed", "autombpo-s1", "autombpo-s2", "autombpo-s3", "autombpo"}
    pooled = p1["arms"]["autombpo"]
    assert set(pooled) == set(summary.ARM_KEYS) and pooled["n"] == 96
    assert pooled["success_rate"] == report["arms"]["autombpo"]["success_rate"] > 0
    assert pooled["p_vs_mbpo"] < 1e-6 and p1["arms"]["mbpo"]["p_vs_mbpo"] is None
    assert pooled["iqm"] == report["rliable"]["arms"]["autombpo"]["iqm"]
    first = p1["improvement"][0]
    assert (first["x"], first["y"], first["n"]) == ("autombpo", "mbpo", [96, 32]) and first["probability"] == 1.0


def test_a_withdrawn_key_at_the_top_of_the_study_summary_is_refused(docs: Path) -> None:
    (docs.parent / "summary.json").write_text(json.dumps({"p_value": 0.014}))
    with pytest.raises(ValueError, match="p_value"):
        sp.report(docs, None)


def test_rliable_numbers_stand_beside_the_protocols(docs: Path) -> None:
    report = sp.report(docs, None)
    rl = report["rliable"]
    assert (rl["unit"], rl["reps"], rl["seed"]) == ("run", robust.REPS, robust.SEED)
    assert set(rl["arms"]) == set(report["arms"])
    pooled = rl["arms"]["autombpo"]
    assert pooled["n"] == 96 and pooled["mean"] == pytest.approx(report["arms"]["autombpo"]["final_mean"])
    assert pooled["iqm_ci95"][0] <= pooled["iqm"] <= pooled["iqm_ci95"][1]
    pairs = {(p["x"], p["y"]) for p in rl["improvement"]}
    assert pairs == {(x, y) for x in ("autombpo", "autombpo-s1", "autombpo-s2", "autombpo-s3")
                     for y in ("mbpo", "best-fixed")}
    table = (docs / "table.md").read_text()
    assert "| autombpo | 96 | " in table.split("### rliable: final return per run")[1]
    assert "| autombpo | mbpo | 96 against 32 | 1.000 |" in table


def test_an_unfinished_study_is_not_complete(docs: Path) -> None:
    (docs / "results" / "autombpo-s3" / "c3.json").unlink()
    summary = sp.report(docs, None)
    assert summary["arms"]["autombpo-s3"]["n"] == 24
    assert summary["arms"]["autombpo"]["n_seeds"] == 24
    assert summary["decision"]["complete"] is False


def test_a_ppo_seed_whose_first_chunk_is_running_stays_out_of_the_pooled_arm(docs: Path) -> None:
    for chunk in (docs / "results" / "autombpo-s3").glob("c*.json"):
        chunk.unlink()
    summary = sp.report(docs, None)
    pooled = summary["arms"]["autombpo"]
    assert pooled["arms"] == ["autombpo-s1", "autombpo-s2"] and pooled["n_seeds"] == 32
    assert pooled["p_vs_mbpo"] < 1e-6 and summary["decision"]["complete"] is False
    assert "autombpo-s3" not in summary["arms"]


def test_schedules_count_the_controllers_model_trainings(docs: Path) -> None:
    sched = sp.report(docs, None)["schedules"]
    assert sched["mbpo"]["model_trainings_per_epoch"] == 4 and sched["mbpo"]["model_trained_share"] == 0.5
    assert sched["best-fixed"]["model_trainings_per_epoch"] == 8 and sched["best-fixed"]["model_trained_share"] == 1
    s1 = sched["autombpo-s1"]
    assert s1["n"] == 32 and len(s1["model_trained_share"]) == 16
    assert s1["model_trainings_per_epoch"] == [8.0, 4.0]  # half the seeds train in the second epoch
    assert s1["model_trained_share"][:8] == [1.0] * 8 and s1["model_trained_share"][8] == 0.5
    assert s1["real_ratio_per_epoch"] == pytest.approx([0.1, 0.1])


def test_the_hyper_reward_scores_fixed_arms_as_if_a_controller_had_decided(docs: Path) -> None:
    rewards = sp.report(docs, None)["hyper_rewards"]
    # 16 hyper-steps: MBPO trains in half of them (no net bonus), the best fixed one in all.
    assert rewards["mbpo"]["decision_term"] == pytest.approx(0.0)
    assert rewards["best-fixed"]["decision_term"] == pytest.approx(-0.05 * 16)
    # autombpo-s1 trains in all 16 on even seeds (-0.8) and in 8 on odd ones (0).
    assert rewards["autombpo-s1"]["decision_term"] == pytest.approx(-0.4)
    arms, _ = results.load_results(docs / "results")
    returns = [arms["mbpo"][s] for s in sp.EVAL_SEEDS]
    expected = sum((r[0] + 1300.0) / 300 + (r[1] + 1000.0) / 300 for r in returns) / len(returns)
    assert rewards["mbpo"]["return_term"] == pytest.approx(expected)
    assert rewards["mbpo"]["total"] == pytest.approx(rewards["mbpo"]["return_term"])
    assert "| best-fixed | 32 |" in (docs / "table.md").read_text().split("hyper-MDP's reward")[1]


def test_the_drawings_are_svg_and_png(docs: Path) -> None:
    sp.report(docs, None, draw=True)
    for name in ("finals", "curves", "profiles", "improvement", "schedules"):
        ET.parse(docs / f"{name}.svg")
        assert (docs / f"{name}.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    labels = ET.parse(docs / "finals.svg").getroot().itertext()
    assert "autombpo (n 96)" in "".join(labels)


def test_a_kit_keeps_the_returns_of_the_attempt_that_counted(tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "trajectories").mkdir(parents=True)
    (run / "csv").mkdir()
    (run / "config.toml").write_text(CONFIG)
    counted, lost = 0xABCDEF, 0x123
    (run / "trajectories" / f"ep000007-{counted:016x}.bin").write_bytes(b"")
    (run / "trajectories" / f"ep000008-{lost:016x}-incomplete.bin").write_bytes(b"")
    rows = ["epoch,env_steps,time_ms,source,attempt,charts/eval_return",
            f"0,200,1,w,{lost},-5.0", f"0,200,2,w,{counted},-1000.5", f"1,400,3,w,{counted},-300.25"]
    (run / "csv" / "train-episode-0007.csv").write_text("\n".join(rows) + "\n")
    out = tmp_path / "episodes.jsonl"
    assert results.training_episodes(run, out) == 1
    assert json.loads(out.read_text()) == {"episode": 7, "attempt": counted, "returns": [-1000.5, -300.25]}
    # Once the trajectory has left the run dir, what the kit has stays.
    (run / "trajectories" / f"ep000007-{counted:016x}.bin").unlink()
    assert results.training_episodes(run, out) == 1


def test_a_training_kit_reports_stage_means_and_final_means(tmp_path: Path) -> None:
    kit = tmp_path / "train-s1"
    kit.mkdir()
    (kit / "state.json").write_text(json.dumps({"seed": 10000, "stage": 2, "best_stage": 1,
                                                 "best_return": -400.0, "finished": True}))
    (kit / "stages.jsonl").write_text(
        json.dumps({"stage": 0, "episodes": [0, 1], "mean_return": -900.0}) + "\n"
        + json.dumps({"stage": 1, "episodes": [2, 3], "mean_return": -400.0}) + "\n")
    (kit / "episodes.jsonl").write_text("".join(json.dumps({"episode": e, "returns": [-1000.0, -100.0 * e]}) + "\n"
                                                for e in (1, 2, 3)))
    run = results.training(tmp_path)["train-s1"]
    assert run["best_stage"] == 1 and run["learner_seed"] == 10000
    assert run["stages"][0]["final_mean"] is None  # episode 0's returns are not in the kit
    assert run["stages"][1]["final_mean"] == -250.0


def test_each_chunk_names_the_machine_that_made_it_or_none(docs: Path) -> None:
    (docs / "machines.tsv").write_text("mbpo/c0\taaa\nmbpo/c1\taaa\nmbpo/c0\tbbb\ntrain-s1\tccc\n")
    summary = sp.report(docs, None)
    assert summary["machines"]["mbpo"] == {"c0": "bbb", "c1": "aaa", "c2": None, "c3": None}
    assert set(summary["machines"]["autombpo-s1"].values()) == {None}
    assert "| mbpo | bbb: c0; aaa: c1; not recorded: c2 c3 |" in (docs / "table.md").read_text()


def pbt_chunk(first_seed: int, finals: list[float]) -> dict:
    knobs = lambda beta: {"real_ratio": beta, "policy_updates": 20, "rollout_length": 1, "model_train_every": 50}
    members = [{"member": m, "initial": knobs(0.05), "final": knobs(0.05 * (m + 1)), "returns": [-1200.0, f]}
               for m, f in enumerate(finals)]
    return {"members": members,
            "events": [{"epoch": 0, "member": 0, "action": {"Exploit": {"from": 1}}, "knobs": knobs(0.1)},
                       {"epoch": 0, "member": 1, "action": "Upload", "knobs": knobs(0.1)},
                       {"epoch": 0, "member": 2, "action": "Explore", "knobs": knobs(0.2)}],
            "trajectories": [{"member": m, "seed": first_seed + m, "returns": [-1200.0, f]}
                             for m, f in enumerate(finals)]}


def test_pbt_is_summarised_by_population_with_its_best_members_knobs(docs: Path) -> None:
    write_chunk(docs / "results", "pbt", 0, pbt_chunk(3000, [-400.0, -200.0, -600.0]))
    write_chunk(docs / "results", "pbt", 1, pbt_chunk(3008, [-300.0, float("nan"), -500.0]))
    summary = sp.report(docs, None)
    pbt = summary["pbt"]
    c0, c1 = pbt["populations"]["c0"], pbt["populations"]["c1"]
    assert (c0["exploits"], c0["explores"]) == (1, 1)
    assert c0["best_member"]["seed"] == 3001 and c0["best_member"]["knobs"]["real_ratio"] == pytest.approx(0.1)
    assert c0["final_mean"] == pytest.approx(-400.0)
    assert c1["final_mean"] == pytest.approx(-400.0), "a non-finite member is left out, not averaged"
    assert c1["best_member"]["seed"] == 3008
    assert pbt["population_means"] == [pytest.approx(-400.0), pytest.approx(-400.0)]
    assert summary["arms"]["pbt"]["n"] == 5 and summary["arms"]["pbt"]["failed"] == [3009]
    assert "| c0 | 3000-3002 | 1 | 1 | -400.0 | 3001: -200.0 | 0.10, 20, 1, 50 |" in (docs / "table.md").read_text()
