"""make study-eval's checks (autombpo_study.machine, autombpo_study.reeval): the machine id, the
bit-for-bit check and the comparison of committed with re-evaluated returns, on small made-up
results."""

import json
from pathlib import Path

from autombpo_study import machine as sm
from autombpo_study import reeval as sr

CPUINFO = """processor\t: 0
vendor_id\t: GenuineIntel
cpu family\t: 6
model\t\t: 106
model name\t: Intel(R) Xeon(R) Processor @ 2.60GHz
flags\t\t: fpu sse4_1 sse4_2 avx avx2 fma avx512f avx512_vnni hypervisor

processor\t: 1
vendor_id\t: OtherVendor
flags\t\t: fpu
"""


def eval_result(returns: dict[int, list[float]]) -> dict:
    return {"controller_runs": [{"seed": s, "returns": r} for s, r in returns.items()]}


def test_cpuinfo_reads_the_first_processor_and_only_dispatch_flags() -> None:
    cpu = sm.cpuinfo(CPUINFO)
    assert cpu["vendor"] == "GenuineIntel" and cpu["family"] == "6" and cpu["model"] == "106"
    assert cpu["isa"] == ["sse4_1", "sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_vnni"]


def test_the_machine_id_follows_the_description_and_is_recorded_once(tmp_path: Path) -> None:
    a = {"cpu": sm.cpuinfo(CPUINFO), "packages": {"torch": "2.13.0"}}
    b = {"cpu": {**sm.cpuinfo(CPUINFO), "isa": ["avx2", "fma"]}, "packages": {"torch": "2.13.0"}}
    ia, ib = sm.machine(tmp_path, a), sm.machine(tmp_path, b)
    assert ia != ib and sm.machine(tmp_path, json.loads(json.dumps(a))) == ia
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([f"{ia}.json", f"{ib}.json"])
    assert json.loads((tmp_path / f"{ia}.json").read_text()) == a


def test_the_described_machine_has_an_id(tmp_path: Path) -> None:
    description = sm.describe_machine()
    assert description["packages"]["numpy"]
    assert len(sm.machine(tmp_path, description)) == 12


def test_made_on_takes_the_units_last_machine(tmp_path: Path) -> None:
    assert sm.made_on(tmp_path, "mbpo/c0") is None
    (tmp_path / "units" / "mbpo").mkdir(parents=True)
    (tmp_path / "units" / "mbpo" / "c0.json").write_text('{"machines": ["aaa", "ccc"], "seconds": [1]}')
    (tmp_path / "units" / "mbpo" / "c1.json").write_text('{"machines": ["bbb"], "seconds": [1]}')
    (tmp_path / "units" / "train-s1.json").write_text('{"machines": [], "seconds": [1]}')
    assert sm.made_on(tmp_path, "mbpo/c0") == "ccc"
    assert sm.made_on(tmp_path, "mbpo/c1") == "bbb"
    assert sm.made_on(tmp_path, "train-s1") is None


def test_same_refuses_returns_that_differ_in_one_bit(tmp_path: Path) -> None:
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    a.write_text(json.dumps(eval_result({1: [-100.0, -50.0]})))
    b.write_text(json.dumps(eval_result({1: [-100.0, -50.00000000000001]})))
    assert sr.same(a, a)
    assert not sr.same(a, b)


def test_compare_pairs_committed_and_reevaluated_runs_by_seed(tmp_path: Path) -> None:
    docs, reeval = tmp_path / "docs", tmp_path / "reeval"
    committed = {s: [-1000.0, -200.0 - s] for s in range(8)}
    again = {s: [-1000.0, -200.0 - s] if s < 3 else [-900.0, -250.0 - 2 * s] for s in range(8)}
    (docs / "results" / "autombpo-s1").mkdir(parents=True)
    (docs / "results" / "autombpo-s1" / "c0.json").write_text(json.dumps(eval_result(committed)))
    (reeval / "autombpo-s1" / "c0").mkdir(parents=True)
    (reeval / "autombpo-s1" / "c0" / "eval.json").write_text(json.dumps(eval_result(again)))
    # A re-evaluated chunk with nothing committed to compare with is left out.
    (reeval / "autombpo-s2" / "c0").mkdir(parents=True)
    (reeval / "autombpo-s2" / "c0" / "eval.json").write_text(json.dumps(eval_result(again)))
    result = sr.compare(docs, reeval)
    assert list(result) == ["autombpo-s1"]
    d = result["autombpo-s1"]
    assert d["seeds"] == 8 and d["identical"] == 3
    assert d["committed"]["final_mean"] == -203.5
    assert d["reevaluated"]["final_mean"] == sum(again[s][-1] for s in range(8)) / 8
    assert d["tests"]["paired_n"] == 8 and d["tests"]["mean_difference"] < 0
    assert "| autombpo-s1 | 8 | 3 |" in sr.compare_table(result)
    assert list(sr.compare(docs, reeval, ["autombpo-s2"])) == []


def test_compare_of_identical_returns_has_no_paired_p(tmp_path: Path) -> None:
    docs, reeval = tmp_path / "docs", tmp_path / "reeval"
    runs = eval_result({s: [-1000.0, -200.0 - s] for s in range(8)})
    (docs / "results" / "mbpo").mkdir(parents=True)
    (docs / "results" / "mbpo" / "c0.json").write_text(json.dumps(runs))
    (reeval / "mbpo" / "c0").mkdir(parents=True)
    (reeval / "mbpo" / "c0" / "eval.json").write_text(json.dumps(runs))
    d = sr.compare(docs, reeval)["mbpo"]
    assert d["identical"] == 8 and d["tests"]["paired_p"] is None
    assert json.loads(json.dumps(d, allow_nan=False)) == d
