"""The study's workflow (workflow/Snakefile) over its protocol files, against the committed
results: the protocols are what the committed results hold, Snakemake finds nothing to do on
them, and a missing unit reruns that unit and what is derived from it, nothing else. Protocol 3
(before its runs): its training runs and phase chunks, every arm of a phase on 8 seeds, one unit
on one machine, beside protocols 1 and 2 expanding as they did."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from autombpo_study import unit
from autombpo_study.results import runs_of
from autombpo_study.workflow import Study, load_protocol

ROOT = Path(__file__).resolve().parents[2]
PROTOCOL_3 = "workflow/protocols/protocol-3.yaml"
# The study config runs protocol 3 too; the tests of a complete study are of protocols 1 and 2,
# the ones complete, and protocol 3's tests set up its part themselves.
CONFIG = yaml.safe_load((ROOT / "workflow" / "study.yaml").read_text())
CONFIG["protocols"] = [p for p in CONFIG["protocols"] if p != PROTOCOL_3]
ONLY_DONE = f"protocols=[{','.join(CONFIG['protocols'])}]"


def study(**overrides) -> Study:
    return Study({**CONFIG, **overrides}, ROOT)


def dry_run(*args: str) -> dict[str, int]:
    """Rule -> jobs Snakemake would run, on protocols 1 and 2 unless `args` names the protocols."""
    args = list(args)
    if not any(a.startswith("protocols=") for a in args):
        # One --config takes every key=value after it (a second would replace the first).
        args = [*args[:args.index("--config") + 1], ONLY_DONE, *args[args.index("--config") + 1:]] \
            if "--config" in args else [*args, "--config", ONLY_DONE]
    out = subprocess.run([sys.executable, "-m", "snakemake", "-s", "workflow/Snakefile", "--cores", "2", "--dry-run",
                          *args], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    if "Nothing to be done" in out.stdout + out.stderr:
        return {}
    stats = out.stdout[out.stdout.index("Job stats:"):].split("\n\n")[0]
    return {m[1]: int(m[2]) for m in re.finditer(r"^(\w+)\s+(\d+)$", stats, flags=re.M) if m[1] != "total"}


@pytest.fixture
def copy(tmp_path: Path) -> Path:
    """The committed study in a folder of its own, to remove files from, every file of the same
    time (a checkout's times are the order git wrote the files in)."""
    shutil.copytree(ROOT / "docs" / "study", tmp_path / "study", ignore=shutil.ignore_patterns("protocol-3"))
    for f in (tmp_path / "study").rglob("*"):
        os.utime(f, (1e9, 1e9))
    return tmp_path / "study"


def test_every_committed_result_is_a_unit_of_its_protocol_on_its_seeds() -> None:
    s = study()
    chunks = {(c.protocol, c.arm, c.k): c for c in s.chunks()}
    committed = sorted((ROOT / "docs" / "study").glob("protocol-[12]/results/*/c*.json"))
    assert len(committed) == len(chunks) == 66
    # Protocol 3's results, while it runs: each a chunk of it on its seeds.
    chunks |= {(c.protocol, c.arm, c.k): c for c in study(protocols=WITH_3).chunks("protocol-3")}
    committed += sorted((ROOT / "docs" / "study").glob("protocol-3/results/*/c*.json"))
    for path in committed:
        c = chunks[(path.parents[2].name, path.parent.name, int(path.stem[1:]))]
        assert sorted(runs_of(json.loads(path.read_text()))) == c.seeds, path


def test_the_committed_study_has_nothing_left_to_do(copy: Path) -> None:
    assert dry_run("--config", f"study={copy}") == {}


def test_no_unit_reruns_for_the_checkouts_file_times() -> None:
    """Only what is derived may run again for file times (and it writes the same bytes:
    test_committed.py)."""
    assert set(dry_run()) <= {"tables", "report", "grid", "all"}


def test_a_missing_result_reruns_its_unit_its_protocols_tables_and_the_report(copy: Path) -> None:
    (copy / "protocol-2" / "results" / "mbpo" / "c1.json").unlink()
    assert dry_run("--config", f"study={copy}") == {"chunk": 1, "tables": 1, "report": 1, "all": 1}


def test_a_missing_training_record_reruns_the_run_and_its_controllers_chunks(copy: Path) -> None:
    (copy / "protocol-1" / "units" / "train-s2.json").unlink()
    # autombpo-s2 and untrained-s2 (4 chunks each), long-autombpo-s2 (2), protocol 2's argmax-s2
    # and sample-s2 (2 each).
    assert dry_run("--config", f"study={copy}") == {"train": 1, "chunk": 14, "tables": 2, "report": 1, "all": 1}


def test_make_study_eval_reevaluates_the_shipped_controllers_committed_chunks(tmp_path: Path) -> None:
    # Into an output folder of its own: a re-evaluation already made in study-results is done.
    assert dry_run("reeval", "--config", f"out={tmp_path}") == {"reeval_chunk": 18, "reeval": 1}


def test_the_shared_tables_derive_from_the_units_records_as_committed(copy: Path) -> None:
    s = study(study=str(copy))
    for protocol in s.protocols:
        for table in ("machines.tsv", "durations.tsv"):
            (copy / protocol / table).unlink()
        unit.tables(s, protocol)
        for table in ("machines.tsv", "durations.tsv"):
            assert (copy / protocol / table).read_text() == (ROOT / "docs" / "study" / protocol / table).read_text()


def test_a_unit_lands_its_file_whole_by_rename(tmp_path: Path) -> None:
    path = tmp_path / "results" / "mbpo" / "c0.json"
    unit.write_atomic(path, "{}\n")
    unit.write_record(tmp_path / "units" / "mbpo" / "c0.json", ["abc"], [12])
    assert path.read_text() == "{}\n"
    assert json.loads((tmp_path / "units" / "mbpo" / "c0.json").read_text()) == {"machines": ["abc"], "seconds": [12]}
    assert not list(tmp_path.rglob(".*.tmp"))


def test_the_smoke_check_runs_one_chunk_of_every_arm() -> None:
    check = yaml.safe_load((ROOT / "workflow" / "check.yaml").read_text())
    s = study(**check)
    assert {c.k for c in s.chunks()} == {0} and len(s.chunks()) == 15 + 8
    assert not s.grid and s.study == ROOT / "target" / "study-check" / "study"


def test_the_slurm_profile_runs_the_same_workflow(copy: Path) -> None:
    """make test-cluster runs it on a cluster; here, its units' time limits and their memory a
    CPU (they share nodes behind the study's router, not a node each)."""
    assert dry_run("--profile", "workflow/profiles/slurm", "--config", f"study={copy}") == {}
    (copy / "protocol-1" / "results" / "pbt" / "c2.json").unlink()
    out = subprocess.run([sys.executable, "-m", "snakemake", "-s", "workflow/Snakefile", "--profile",
                          "workflow/profiles/slurm", "--dry-run", "--config", f"study={copy}", ONLY_DONE],
                         cwd=ROOT, capture_output=True, text=True, check=True).stdout
    chunk = out[out.index("rule chunk:"):].split("\n\n")[0]
    assert "runtime=180" in chunk and "mem_mb_per_cpu=1024" in chunk and "exclusive" not in chunk


WITH_3 = [*CONFIG["protocols"], PROTOCOL_3]
PHASES = {"primary": ["mbpo", "best-fixed", *(f"autombpo-s{s}" for s in range(1, 6))],
          "ablation": [f"nobonus-s{s}" for s in (1, 2, 3)], "ror-3": ["ror-r1", "ror-r2", "ror-r3"],
          "pbt": ["pbt"], "ror-6": ["ror-r4", "ror-r5", "ror-r6"]}


def test_protocol_3_is_its_training_runs_and_phase_chunks_of_8_seeds_every_arm() -> None:
    s = study(protocols=WITH_3)
    p = s.protocols["protocol-3"]
    assert {n: (t["seed"], t.get("set", [])) for n, t in p.training.items()} == {
        "train-s4": (50000, []), "train-s5": (60000, []),
        **{f"train-nobonus-s{i}": (10000 * i, ["hyper.model_decision_bonus=0"]) for i in (1, 2, 3)},
        **{f"train-r{r}": (40000 + 100 * (r - 1), ["learner.algorithm=ror"]) for r in range(2, 7)}}
    assert [c.controller() for c in p.chunks() if c.k == 0 and c.arm.startswith("ror-")] == [
        ("protocol-1", "train-ror", "best"), *(("protocol-3", f"train-r{r}", "best") for r in range(2, 7))]
    pbt = p.arms["pbt"]
    members = {pbt["member_seeds"] + 16 * (m - 1) + k for k in range(16) for m in range(1, pbt["population"])}
    assert members == set(range(7000, 7144))
    chunks = p.phase_chunks()
    assert {ph: sum(pc.phase == ph for pc in chunks) for ph in PHASES} == {
        "primary": 8, "ablation": 8, "ror-3": 8, "pbt": 2, "ror-6": 8}
    for pc in chunks:
        # Every arm of the phase on the chunk's 8 seeds, each arm's chunk on all of them.
        assert pc.arms == PHASES[pc.phase] and len(pc.seeds) == 8
        for arm in pc.arms:
            assert sorted(x for c in pc.chunks if c.arm == arm for x in c.seeds) == pc.seeds
        window = 6000 + 8 * pc.k
        assert pc.seeds == list(range(window, window + 8))
    assert sum(c.count for pc in chunks if pc.phase == "primary" for c in pc.chunks) == 448
    assert [len(pc.chunks) for pc in chunks if pc.phase == "pbt"] == [8, 8]
    assert [pc.unit for pc in s.phase_chunks("protocol-3")] == [pc.unit for pc in chunks]
    assert s.units("protocol-3") == [*p.training, *(pc.unit for pc in chunks)]
    landed = {(c.arm, c.k) for c in s.chunks("protocol-3")}
    assert landed == {(c.arm, c.k) for pc in chunks for c in pc.chunks} and len(landed) == 128 + 16
    # A population's rules are PROTOCOL-3.md's, its members on their own seeds: member 0 on the
    # population's seed, the others on 7000 + 16 (m - 1) + K.
    pops = [c for c in s.chunks("protocol-3") if c.arm == "pbt"]
    assert [c.seeds for c in pops] == [[6000 + k] for k in range(16)]
    sets = unit.pbt_sets(pops[15])
    assert sets[-1] == "pbt.member_seeds=[6015,7015,7031,7047,7063,7079,7095,7111,7127,7143]"
    assert {"pbt.resample_probability=0.25", "pbt.redraw_after_copy=true", "pbt.perturb_probability=1.0",
            "pbt.start_real_ratio=[0.025, 0.1]", "pbt.start_policy_updates=[16, 20]",
            "pbt.start_model_train_every=[25, 50, 100]"} == set(sets[:-1])
    # Protocol 3 runs on the worker's own kernels, protocols 1 and 2 on libtorch's, as they did.
    assert [s.protocols[n].kernels for n in ("protocol-1", "protocol-2", "protocol-3")] == ["libtorch", "libtorch", "own"]
    # Protocol 1's population keeps its command: no member seeds, no rules of protocol 3's.
    assert unit.pbt_sets(study().chunk("protocol-1", "pbt", 0)) == []
    # The phases' order, training with its phase: A first.
    ranks = [p.priority(u) for u in ("train-s4", "primary/c0", "train-nobonus-s1", "ablation/c3", "train-r2",
                                      "ror-3/c0", "pbt/c0", "train-r6", "ror-6/c7")]
    assert ranks == [6, 5, 4, 4, 3, 3, 2, 1, 1]
    assert p.priority("train-nobonus-s1") == p.priority("ablation/c0")


def test_protocols_1_and_2_expand_as_before_beside_protocol_3() -> None:
    before, after = study(), study(protocols=WITH_3)
    for name in ("protocol-1", "protocol-2"):
        assert after.units(name) == before.units(name)
        assert [(c.arm, c.k, c.seeds) for c in after.chunks(name)] == [(c.arm, c.k, c.seeds) for c in before.chunks(name)]
        assert after.phase_chunks(name) == [] and all(after.protocols[name].priority(u) == 0 for u in after.units(name))
    assert set(before.targets()) < set(after.targets())
    assert after.chunked() == ["protocol-1", "protocol-2"]


def test_a_protocol_whose_phases_miss_an_arm_is_refused(tmp_path: Path) -> None:
    data = yaml.safe_load((ROOT / PROTOCOL_3).read_text())
    data["phases"]["ror-6"]["arms"].remove("ror-r6")
    (tmp_path / "p.yaml").write_text(yaml.safe_dump(data))
    with pytest.raises(ValueError, match="its phases' arms are not its arms"):
        load_protocol(tmp_path / "p.yaml")


def test_the_protocol_3_dag_is_its_training_runs_and_phase_chunks(copy: Path) -> None:
    # Protocol 3's config hash is committed before its first run (PROTOCOL-3.md).
    (copy / "protocol-3").mkdir()
    shutil.copy(copy / "protocol-1" / "config.sha256", copy / "protocol-3" / "config.sha256")
    jobs = dry_run("--config", f"study={copy}", f"protocols=[{','.join(WITH_3)}]")
    phases = {}
    for rule, n in jobs.items():
        if rule.startswith("protocol_3_"):
            phase = re.sub(r"_c\d+$", "", rule.removeprefix("protocol_3_")).replace("_", "-")
            phases[phase] = phases.get(phase, 0) + n
    assert phases == {"primary": 8, "ablation": 8, "ror-3": 8, "pbt": 2, "ror-6": 8}
    assert {r: n for r, n in jobs.items() if not r.startswith("protocol_3_")} == {
        "train": 10, "tables": 1, "report": 1, "all": 1}


class FakeRunner:
    """unit.Runner's side of a phase chunk without the binaries: each run writes its result
    file as the learner would, and counts itself."""

    def __init__(self, s: Study, here: str, fail_at: str | None = None):
        self.study, self.preset, self.here, self.fail_at, self.ran = s, "study-pendulum", here, fail_at, []
        self.kernels = "libtorch"

    def check_protocol(self, protocol: str) -> None:
        self.kernels = self.study.protocols[protocol].kernels

    def machine(self) -> str:
        return self.here

    def learner_output(self, *args: str) -> str:
        return " ".join(args)

    def fixed(self, tag: str, out: Path, args: list[str]) -> int:
        # A fixed schedule resumes from what its run dir holds.
        self.ran.append(out.parent.name + (" resumed" if out.exists() else ""))
        seed, runs = int(args[args.index("--seed") + 1]), int(args[args.index("--runs") + 1])
        out.mkdir(parents=True, exist_ok=True)
        (out / "baseline.json").write_text(json.dumps({"seeds": list(range(seed, seed + runs)), "runs": [[0.0]] * runs}))
        return 10

    def evaluate(self, tag: str, c, out: Path) -> int:
        if c.arm == self.fail_at:
            raise SystemExit("interrupted")
        self.ran.append(c.arm)
        out.mkdir(parents=True, exist_ok=True)
        (out / "eval.json").write_text(json.dumps({"controller_runs": [{"seed": x, "returns": [0.0]} for x in c.seeds]}))
        return 20


    def pbt(self, tag: str, c, out: Path) -> int:
        self.ran.append(f"{c.arm}/c{c.k}")
        out.mkdir(parents=True, exist_ok=True)
        (out / "pbt.json").write_text(json.dumps({"seed": c.first, "sets": unit.pbt_sets(c)}))
        return 30


def test_a_pbt_phase_chunk_runs_its_8_populations_and_lands_each(tmp_path: Path) -> None:
    s = study(protocols=WITH_3, study=str(tmp_path / "study"), out=str(tmp_path / "out"))
    runner = FakeRunner(s, "m1")
    unit.phase(runner, s.phase_chunk("protocol-3", "pbt", 1))
    assert runner.ran == [f"pbt/c{k}" for k in range(8, 16)]
    for k in range(8, 16):
        result = json.loads(s.result(s.chunk("protocol-3", "pbt", k)).read_text())
        assert result["seed"] == 6000 + k and result["landed"]["unit"] == "pbt/c1"
        assert result["sets"][-1].startswith(f"pbt.member_seeds=[{6000 + k},{7000 + k},")
    assert json.loads(s.record("protocol-3", "pbt/c1").read_text()) == {"machines": ["m1"], "seconds": [8 * 30]}


def test_a_phase_chunk_runs_every_arm_on_one_machine_and_lands_them_naming_it(tmp_path: Path, capsys) -> None:
    s = study(protocols=WITH_3, study=str(tmp_path / "study"), out=str(tmp_path / "out"))
    pc = s.phase_chunk("protocol-3", "primary", 2)
    # Interrupted in its fourth arm: the finished three are kept for this machine.
    with pytest.raises(SystemExit):
        unit.phase(FakeRunner(s, "m1", fail_at="autombpo-s2"), pc)
    assert not (tmp_path / "study").exists()
    again = FakeRunner(s, "m1")
    unit.phase(again, pc)
    assert again.ran == ["autombpo-s2", "autombpo-s3", "autombpo-s4", "autombpo-s5"]
    results = {arm: json.loads(s.result(c).read_text()) for arm, c in zip(pc.arms, pc.chunks)}
    for arm, result in results.items():
        assert sorted(runs_of(result)) == list(range(6016, 6024))
        assert result["landed"]["unit"] == "primary/c2" and result["landed"]["machine"] == "m1"
        assert result["landed"]["commit"] == unit.code_commit() and result["landed"]["kernels"] == "own"
    hashes = {arm: r["landed"]["config_sha256"] for arm, r in results.items()}
    assert hashes["best-fixed"] != hashes["mbpo"] == hashes["autombpo-s1"]
    assert json.loads(s.record("protocol-3", "primary/c2").read_text()) == {"machines": ["m1"], "seconds": [2 * 10 + 5 * 20]}
    # Begun on another machine, the chunk runs again whole from its seeds.
    with pytest.raises(SystemExit):
        unit.phase(FakeRunner(s, "m1", fail_at="autombpo-s1"), s.phase_chunk("protocol-3", "primary", 3))
    elsewhere = FakeRunner(s, "m2")
    unit.phase(elsewhere, s.phase_chunk("protocol-3", "primary", 3))
    assert elsewhere.ran == PHASES["primary"]
    assert "began on m1: its finished chunks (mbpo/c3, best-fixed/c3) discarded" in capsys.readouterr().out
    assert json.loads(s.record("protocol-3", "primary/c3").read_text())["machines"] == ["m2"]


def test_protocol_3_lands_by_phase_chunks_only(copy: Path) -> None:
    """An arm's chunk of protocol 3 is never a unit of its own (its seeds' other arms would run
    elsewhere): no other rule than its phase chunk's makes those files."""
    (copy / "protocol-3").mkdir()
    shutil.copy(copy / "protocol-1" / "config.sha256", copy / "protocol-3" / "config.sha256")
    results = Path(os.path.relpath(copy / "protocol-3" / "results", ROOT))
    with_3 = ("--config", f"study={copy}", f"protocols=[{','.join(WITH_3)}]")
    # train-s4 and train-s5 first: autombpo-s4 and -s5 run in the chunk.
    assert dry_run(str(results / "mbpo" / "c0.json"), *with_3) == {"train": 2, "protocol_3_primary_c0": 1}
    # A population lands by its phase chunk, the other 7 of the chunk's 8 with it.
    assert dry_run(str(results / "pbt" / "c0.json"), *with_3) == {"protocol_3_pbt_c0": 1}
    for target in (results / "mbpo" / "c0.json", results / "pbt" / "c0.json"):
        out = subprocess.run([sys.executable, "-m", "snakemake", "-s", "workflow/Snakefile", "--cores", "2", "--dry-run",
                              str(target), "--allowed-rules", "chunk", *with_3], cwd=ROOT, capture_output=True, text=True)
        assert out.returncode != 0 and "MissingRuleException" in out.stdout + out.stderr, out.stdout + out.stderr
